"""One lookup from a policy spec (what a user types) to a policy the evaluator can run."""

from __future__ import annotations

from pathlib import Path

from agents.planners import POLICIES, Policy, make_policy


def resolve_policy(spec: str, name: str | None = None) -> Policy:
    """The policy a spec names: a planner of `agents.planners.POLICIES` or a trained SB3 model.

    A trained model is given by its run folder (holding ``model.zip``) or a model ``.zip`` and
    comes back as an `agents.sb3_policy.SB3Policy` labelled ``name`` (default: ``<algo>-<forecast>``
    of its run); planners keep their own names. A missing model raises FileNotFoundError, anything
    else ValueError.
    """
    if spec in POLICIES:
        return make_policy(spec)
    path = Path(spec)
    if path.suffix == ".zip" or path.is_dir():
        if path.is_dir() and not (path / "model.zip").is_file():
            raise FileNotFoundError(f"trained policy {spec!r}: the run folder holds no model.zip")
        if not (path.is_dir() or path.is_file()):
            raise FileNotFoundError(
                f"trained policy {spec!r} does not exist (expected a run folder holding model.zip, "
                "or a model .zip)"
            )
        from agents.sb3_policy import SB3Policy  # SB3 and torch only when a trained policy is asked for

        return SB3Policy.from_path(path, name=name)
    raise ValueError(
        f"unknown policy {spec!r}; expected one of {sorted(POLICIES)}, a trained run folder or a model .zip"
    )
