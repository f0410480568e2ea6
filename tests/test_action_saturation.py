"""benchmarks.action_saturation: where a PPO policy's Gaussian lies against the action bounds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import action_saturation


def test_saturation_counts_means_past_the_bounds_and_the_samples_left_inside() -> None:
    # component 0: far past the upper bound, on it, well inside; component 1: past the lower bound
    mean = np.array([[3.0, -1.5], [1.0, -1.5], [0.0, -1.5], [0.0, 0.0]])
    std = np.full_like(mean, 0.2)
    first, second = action_saturation.saturation(mean, std)
    assert first["past_bound"] == pytest.approx(0.25) and first["past_bound_by_std"] == pytest.approx(0.25)
    # inside: ~0 for the mean 10 std past, 0.5 on the bound, ~1 for the two at 0
    assert first["samples_inside"] == pytest.approx((0.0 + 0.5 + 1.0 + 1.0) / 4, abs=1e-4)
    assert second["past_bound"] == pytest.approx(0.75) and second["past_bound_by_std"] == pytest.approx(0.75)
    # a mean 2.5 std past -1 leaves 0.0062 of its samples inside
    assert second["samples_inside"] == pytest.approx((3 * 0.0062 + 1.0) / 4, abs=1e-4)
    assert first["mean_percentiles"]["50"] == pytest.approx(0.5)


def test_cli_reads_a_shipped_policy_and_refuses_a_planner(tmp_path, capsys) -> None:
    out = tmp_path / "saturation.json"
    assert action_saturation.main(["ppo-none-plaza", "--limit", "1", "--quiet", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "ppo-none-plaza on 1 episodes of plaza-5-all" in printed and "samples inside" in printed
    result = json.loads(out.read_text())["policies"]["ppo-none-plaza"]
    assert result["states"] > 10 and len(result["components"]) == 2
    for row in result["components"]:
        assert 0.0 <= row["samples_inside"] <= 1.0 and row["past_bound_by_std"] <= row["past_bound"]
    with pytest.raises(SystemExit) as exit_info:
        action_saturation.main(["social-force", "--limit", "1"])
    assert exit_info.value.code == 2
    assert "'social-force' is not a trained policy" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        action_saturation.main(["ppo-none-plaza", "--limit", "0"])
    assert "--limit must be at least 1" in capsys.readouterr().err
