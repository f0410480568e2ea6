"""benchmarks.seed_comparison: pooled rates over training seeds and their differences, from eval JSONL."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents.intervals import paired_rate_difference, rate_difference
from benchmarks.seed_comparison import main
from predictors.integrity import verify_json


def _jsonl(path: Path, outcomes: list[bool], scene: str = "synthetic:plaza-5") -> str:
    with open(path, "w", encoding="utf-8") as fh:
        for i, ok in enumerate(outcomes):
            fh.write(json.dumps({"scene": scene, "index": i, "success": ok, "collision": not ok}) + "\n")
    return str(path)


def test_groups_pool_their_seeds_and_differ_from_the_reference(tmp_path: Path, capsys) -> None:
    a = [_jsonl(tmp_path / f"a{s}.jsonl", [i % 4 != s for i in range(40)]) for s in range(3)]  # 30 of 40 each
    b = [_jsonl(tmp_path / f"b{s}.jsonl", [i % 2 == 0 for i in range(40)]) for s in range(2)]  # 20 of 40 each
    out = tmp_path / "cmp.json"
    assert main([f"none={','.join(a)}", f"dilong={','.join(b)}", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "none: success 0.75" in printed and "of 120 pooled" in printed
    result = verify_json(json.loads(out.read_text()), out)
    pooled = result["groups"]["dilong"]["pooled"]
    assert (pooled["k"], pooled["n"], pooled["rate"]) == (40, 80, 0.5)
    diff = result["differences"]["dilong"]
    want, want_ci = rate_difference(40, 80, 90, 120)
    assert diff["pooled"]["diff"] == pytest.approx(want)
    assert diff["pooled"]["ci"] == [pytest.approx(v, abs=1e-4) for v in want_ci]
    # seed by seed only where both groups have that seed, paired on the shared episodes
    assert len(diff["paired_by_seed"]) == 2
    d0, _ = paired_rate_difference([i % 2 == 0 for i in range(40)], [i % 4 != 0 for i in range(40)])
    assert diff["paired_by_seed"][0]["diff"] == pytest.approx(d0)
    assert "dilong - none: -0.25" in printed


def test_other_episodes_or_a_malformed_line_exit_2_naming_the_file(tmp_path: Path, capsys) -> None:
    a = _jsonl(tmp_path / "a.jsonl", [True] * 5)
    b = _jsonl(tmp_path / "b.jsonl", [True] * 6)
    with pytest.raises(SystemExit) as exc:
        main([f"x={a}", f"y={b}"])
    assert exc.value.code == 2 and f"{b} holds other episodes than {a}" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"scene": "s", "index": 0, "success": True}) + "\n{not json\n")
    with pytest.raises(SystemExit) as exc:
        main([f"x={bad}"])
    assert exc.value.code == 2 and f"{bad}, line 2: expected an episode record" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main([f"x={a}", "--reference", "z"])
    assert exc.value.code == 2 and "--reference 'z' is not one of the groups" in capsys.readouterr().err
