"""benchmarks.learning_curves: binned training outcomes and held-apart evaluations, seeds as a band."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from agents.callbacks import EPISODE_COLUMNS
from benchmarks.learning_curves import last_full_bin, load_curve, main


def _run(folder: Path, outcomes: list[tuple[int, str]], evals: dict[int, list[float]] | None = None) -> Path:
    """A run folder with episodes.csv rows (timesteps, outcome) and optionally evaluations.npz."""
    (folder / "logs").mkdir(parents=True)
    with open(folder / "logs" / "episodes.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=EPISODE_COLUMNS)
        writer.writeheader()
        for steps, outcome in outcomes:
            writer.writerow({
                "timesteps": steps, "env": 0, "return": 1.0, "length": 10, "success": outcome == "success",
                "collision": outcome in ("pedestrian", "obstacle"), "timeout": outcome == "timeout",
                "collision_kind": outcome if outcome in ("pedestrian", "obstacle") else "", "time_s": 2.0,
                "mean_speed": 1.0, "mean_abs_action": 0.5, "action_saturation": 0.1,
            })  # fmt: skip
    if evals:
        (folder / "eval").mkdir()
        np.savez(folder / "eval" / "evaluations.npz", timesteps=np.array(list(evals)),
                 successes=np.array(list(evals.values())))  # fmt: skip
    return folder


def test_curves_bin_outcomes_and_carry_the_held_apart_evaluations(tmp_path: Path, capsys) -> None:
    a = _run(tmp_path / "a", [(10, "success"), (20, "pedestrian"), (30, "success"), (60, "obstacle")],
             {50: [1.0, 0.0], 100: [1.0, 1.0]})  # fmt: skip
    b = _run(tmp_path / "b", [(10, "pedestrian"), (20, "pedestrian"), (60, "success")], {50: [0.0, 0.0]})
    curve = load_curve(a, bin_steps=50)
    assert curve["steps"] == [50, 100] and curve["episodes"] == [3, 1]
    assert curve["success"] == pytest.approx([2 / 3, 0.0])
    assert curve["collision_pedestrian"] == pytest.approx([1 / 3, 0.0]) and curve["collision_obstacle"] == [
        0.0,
        1.0,
    ]
    assert curve["eval_steps"] == [50, 100] and curve["eval_success"] == [0.5, 1.0]
    assert curve["eval_episodes"] == [2, 2]
    out = tmp_path / "out"
    assert main([f"x={a},{b}", f"y={a}", "--bin", "50", "--out", str(out), "--name", "c"]) == 0
    # the bracket is the runs' range, said so; one run has none (not a zero-width interval)
    printed = capsys.readouterr().out
    assert "x: success in the last full bin (100 steps) 0.50 (range 0.00-1.00 over 2 runs)" in printed
    assert "y: success in the last full bin (100 steps) 0.00 (1 run)" in printed
    data = json.loads((out / "c.json").read_text())
    assert [c["eval_success"] for c in data["groups"]["x"]] == [[0.5, 1.0], [0.0]]
    assert (out / "c.png").stat().st_size > 0
    # a run that never evaluated still draws (no held-apart panel data for it)
    assert load_curve(_run(tmp_path / "c", [(5, "timeout")]), 50)["eval_steps"] == []


def test_bad_runs_and_specs_are_refused_by_name(tmp_path: Path, capsys) -> None:
    with pytest.raises(FileNotFoundError, match=r"episodes\.csv is missing"):
        load_curve(tmp_path / "nowhere")
    broken = _run(tmp_path / "r", [(10, "success")])
    (broken / "eval").mkdir()
    (broken / "eval" / "evaluations.npz").write_text("not numpy")
    with pytest.raises(ValueError, match=r"evaluations\.npz is not an SB3 evaluations file"):
        load_curve(broken)
    with pytest.raises(SystemExit) as exit_info:
        main(["no-label-here"])
    assert exit_info.value.code == 2 and "expected LABEL=SOURCE" in capsys.readouterr().err


def test_saved_groups_are_drawn_again_beside_new_runs_and_bad_sources_refused(tmp_path: Path, capsys) -> None:
    a = _run(tmp_path / "a", [(10, "success"), (60, "pedestrian")])
    out = tmp_path / "out"
    assert main([f"old={a}", "--bin", "50", "--out", str(out), "--name", "first"]) == 0
    saved = out / "first.json"
    b = _run(tmp_path / "b", [(10, "pedestrian"), (20, "success")])
    assert main([f"old={saved}#old", f"new={b}", "--bin", "50", "--out", str(out), "--name", "second"]) == 0
    data = json.loads((out / "second.json").read_text())
    # the saved group comes back as it was written, its run folder named as before
    assert data["groups"]["old"] == json.loads(saved.read_text())["groups"]["old"]
    assert data["groups"]["old"][0]["run"] == str(a) and data["groups"]["new"][0]["success"] == [0.5]
    # a label with ", " in it is one group, and a saved group and a run folder can share a label
    assert main([f"a, b={a}", "--bin", "50", "--out", str(out), "--name", "third"]) == 0
    assert (
        main([f"both={out / 'third.json'}#a, b,{b}", "--bin", "50", "--out", str(out), "--name", "fourth"])
        == 0
    )
    both = json.loads((out / "fourth.json").read_text())["groups"]["both"]
    assert [c["run"] for c in both] == [str(a), str(b)]
    cases = {
        f"x={saved}#nothing": "has no group 'nothing'; it has 'old'",
        f"x={tmp_path / 'gone.json'}#old": "gone.json is missing",
    }
    for spec, message in cases.items():
        with pytest.raises(SystemExit) as exit_info:
            main([spec, "--bin", "50", "--out", str(out)])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([f"x={saved}#old", "--bin", "25", "--out", str(out)])
    assert (
        exit_info.value.code == 2
        and "binned at 50 env steps, not 25: pass --bin 50" in capsys.readouterr().err
    )
    edited = json.loads(saved.read_text())
    edited["groups"]["old"][0]["success"] = [1.0, 1.0]
    saved.write_text(json.dumps(edited))
    with pytest.raises(SystemExit) as exit_info:
        main([f"x={saved}#old", "--bin", "50", "--out", str(out)])
    assert exit_info.value.code == 2 and "damaged or was edited" in capsys.readouterr().err
    # a run folder that is not there is refused by name too, not with a traceback
    with pytest.raises(SystemExit) as exit_info:
        main([f"x={tmp_path / 'nowhere'}", "--out", str(out)])
    assert exit_info.value.code == 2 and "episodes.csv is missing" in capsys.readouterr().err


def test_the_summary_skips_a_stub_last_bin() -> None:
    full = {"steps": [50, 100, 150], "episodes": [40, 44, 3]}
    assert last_full_bin([full]) == 1
    assert last_full_bin([full, {"steps": [50, 100], "episodes": [40, 41]}]) == 1
    assert last_full_bin([{"steps": [50, 100], "episodes": [40, 30]}]) == 1
