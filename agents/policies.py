"""One lookup from a policy spec (what a user types) to a policy the evaluator can run.

A spec is a planner's name (`agents.planners.POLICIES`), a shipped trained policy's name
(`shipped_policies`: ``agents/trained/<name>/``, each a run folder with its model, normalisation
statistics, checksums and ``train_config.json``), or the path of a run folder or model ``.zip``.
In Python a shipped policy is one line: ``policy = resolve_policy("ppo-cv-plaza")``.
"""

from __future__ import annotations

from pathlib import Path

from agents.planners import POLICIES, Policy, make_policy

#: Folder of the trained policies shipped with the package, one run folder each.
TRAINED_DIR = Path(__file__).resolve().parent / "trained"


def shipped_policies() -> dict[str, Path]:
    """Name -> run folder of every trained policy shipped in `TRAINED_DIR`."""
    if not TRAINED_DIR.is_dir():
        return {}
    return {p.name: p for p in sorted(TRAINED_DIR.iterdir()) if (p / "model.zip").is_file()}


def trained_policy_path(spec: str) -> Path | None:
    """The run folder or model file of a trained-policy spec (shipped name or path); None for a planner."""
    if spec in POLICIES:
        return None
    shipped = shipped_policies()
    if spec in shipped:
        return shipped[spec]
    path = Path(spec)
    return path if path.suffix == ".zip" or path.is_dir() else None


def resolve_policy(spec: str, name: str | None = None) -> Policy:
    """The policy a spec names: a planner of `agents.planners.POLICIES`, a shipped trained policy
    (`shipped_policies`) or a trained SB3 model.

    A trained model is given by its run folder (holding ``model.zip``) or a model ``.zip`` and
    comes back as an `agents.sb3_policy.SB3Policy` labelled ``name`` (default: ``<algo>-<forecast>``
    of its run); planners keep their own names. A missing model raises FileNotFoundError, anything
    else ValueError.
    """
    if spec in POLICIES:
        return make_policy(spec)
    shipped = shipped_policies()
    if spec in shipped:
        from agents.sb3_policy import SB3Policy

        return SB3Policy.from_path(shipped[spec], name=name or spec)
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
        f"unknown policy {spec!r}; expected one of {sorted(POLICIES)}, a shipped trained policy "
        f"({', '.join(shipped) or 'none installed'}), a trained run folder or a model .zip"
    )
