"""The throughput benchmark's report, from its JSON payload alone: Markdown tables, plots, targets.

`benchmarks.readme` renders the README's Results section with `markdown`; nothing here measures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from benchmarks.machine import describe_machine, save_figure
from predictors.tables import format_table

PLOTS = ("throughput_env.png", "throughput_latency.png")


def verdict(met: bool) -> str:
    return "ok" if met else "MISSED"


def targets(payload: dict) -> list[dict]:
    """Every measured figure that has a target: what, value, unit, op, target, met."""
    out = []
    for e in payload.get("env", {}).get("cases", []):
        if "target" in e:
            out.append({"what": f"env steps/s, {e['case']}", "measured": e["steps_per_s"], **e["target"]})
    for e in payload.get("learn", {}).get("cases", []):
        if "target" in e:
            what = f"PPO learn() steps/s, {e['case']} ({e['workers']})"
            out.append({"what": what, "measured": e["steps_per_s"], **e["target"]})
    for e in payload.get("latency", {}).get("rows", []):
        if "target" in e:
            what = f"{e['predictor']} latency, {e['agents']} agents"
            out.append({"what": what, "measured": e["median_ms"], **e["target"]})
    return out


def ratio_text(ratio: float | None) -> str:
    if ratio is None:
        return "-"
    return f"{ratio:.2f}x" if ratio < 100 else f"{ratio:.0f}x"


def markdown(payload: dict) -> str:
    """The payload's tables (env, vec env, latency, training, memory, targets), from the JSON alone."""
    out: list[str] = []
    machine = payload.get("machine")
    if machine:
        out += [f"Measured on {describe_machine(machine)}; torch threads {payload.get('threads', '-')}.", ""]
    env = payload.get("env") or {}
    if env.get("cases"):
        out.append(
            f"**Env steps/s**, single process, scene `{env.get('scene')}` (random actions, resets "
            f"timed apart; ratio vs `{env.get('baseline', 'none')}`)\n"
        )
        rows = []
        for e in env["cases"]:
            t = e.get("target")
            rows.append(
                [
                    e["case"],
                    round(e["steps_per_s"]),
                    round(e["us_per_step"]),
                    ratio_text(e.get("ratio")),
                    round(e["mean_agents_present"], 1),
                    f">= {t['value']:.0f}: {verdict(t['met'])}" if t else "-",
                ]
            )
        headers = ["case", "steps/s", "us/step", "vs none", "agents present", "target"]
        out += [format_table(headers, rows, markdown=True), ""]
    vec = payload.get("vec_env") or {}
    if vec.get("cases"):
        out.append(
            f"**SubprocVecEnv** ({vec.get('config')}, start method {vec.get('start_method')}; "
            f"ratio vs {vec.get('baseline', 'x1')})\n"
        )
        rows = [
            [
                f"x{e['envs']}",
                round(e["steps_per_s"]),
                ratio_text(e.get("ratio")),
                ratio_text(e.get("vs_single_process")),
                e.get("worker_peak_rss_mb") and round(e["worker_peak_rss_mb"]),
            ]
            for e in vec["cases"]
        ]
        headers = ["workers", "steps/s (total)", "vs x1", "vs single process", "worker peak RSS (MB)"]
        out += [format_table(headers, rows, markdown=True), ""]
    lat = payload.get("latency") or {}
    if lat.get("rows"):
        counts = sorted({e["agents"] for e in lat["rows"]})
        names = list(dict.fromkeys(e["predictor"] for e in lat["rows"]))
        cell = {(e["predictor"], e["agents"]): e for e in lat["rows"]}
        out.append(
            f"**Predictor latency**, median ms per call (S = {lat.get('samples')}, "
            f"{lat.get('horizon_s')} s horizon, scene `{lat.get('scene')}`; in brackets: ratio vs "
            f"{lat.get('baseline')} at the same number of agents)\n"
        )
        rows = []
        for name in names:
            row: list[Any] = [name]
            for n in counts:
                e = cell.get((name, n))
                row.append("-" if e is None else f"{e['median_ms']:.3g} ({ratio_text(e.get('ratio'))})")
            rows.append(row)
        headers = ["predictor", *(f"{n} agent{'s' if n != 1 else ''}" for n in counts)]
        out += [format_table(headers, rows, markdown=True), ""]
    train = payload.get("training") or {}
    if train.get("cases"):
        out.append(
            f"**Training** of the `{train.get('preset')}` Di-Long preset on {train.get('data')} "
            f"({train.get('windows')} windows; ratio vs {train.get('baseline')})\n"
        )
        rows = [
            [
                e["threads"],
                round(e["windows_per_s"], 1),
                ratio_text(e.get("ratio")),
                round(e["ms_per_batch"]),
                round(e["data_ms_per_batch"], 1),
                round(e["epoch_s_estimate"]),
            ]
            for e in train["cases"]
        ]
        headers = [
            "torch threads",
            "windows/s",
            "vs baseline",
            "ms/batch",
            "of it batch building (ms)",
            "s/epoch (estimate)",
        ]
        out += [format_table(headers, rows, markdown=True), ""]
    learn = payload.get("learn") or {}
    if learn.get("cases"):
        out.append(
            f"**PPO learn()** env steps/s, {learn.get('config')} forecasts, scene `{learn.get('scene')}` "
            f"(rollouts and updates; ratio vs {learn.get('baseline')})\n"
        )
        rows = [
            [
                e["case"],
                e["workers"],
                round(e["steps_per_s"]),
                ratio_text(e.get("ratio")),
                f"{100 * e['collect_share']:.0f} %",
                e["torch_threads"],
            ]
            for e in learn["cases"]
        ]
        headers = ["case", "processes", "steps/s", "vs 1 env", "collecting rollouts", "torch threads"]
        out += [format_table(headers, rows, markdown=True), ""]
    if payload.get("peak_rss_mb") is not None:
        phases = payload.get("memory_by_phase_mb") or {}
        rows = [[f"after {k}", round(v)] for k, v in phases.items()]
        rows.append(["peak (this process)", round(payload["peak_rss_mb"])])
        out += ["**Peak memory** (max RSS, MB)\n", format_table(["when", "MB"], rows, markdown=True), ""]
    goals = payload.get("targets") or targets(payload)
    if goals:
        rows = [
            [
                g["what"],
                f"{g['measured']:.4g} {g['unit']}",
                f"{g['op']} {g['value']:g} {g['unit']}",
                verdict(g["met"]),
            ]
            for g in goals
        ]
        out += [
            "**Targets**\n",
            format_table(["figure", "measured", "target", "verdict"], rows, markdown=True),
            "",
        ]
    for note in payload.get("notes", []):
        out.append(f"- {note}")
    return "\n".join(out).rstrip() + "\n"


def plot(payload: dict, out: Path) -> list[str]:
    """``throughput_env.png`` (steps/s bars; when env or vec_env ran) and ``throughput_latency.png``
    (log-log; when latency ran), target lines from the payload; the names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    env = (payload.get("env") or {}).get("cases", [])
    vec = (payload.get("vec_env") or {}).get("cases", [])
    if "env" in payload or "vec_env" in payload:
        bars = [(e["case"], e["steps_per_s"], "#3b78c4") for e in env]
        bars += [(f"SubprocVecEnv x{e['envs']}\n(cv cached)", e["steps_per_s"], "#7aa95c") for e in vec]
        fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(bars) + 2), 3.6))
        if bars:
            ax.bar(range(len(bars)), [b[1] for b in bars], color=[b[2] for b in bars])
            ax.set_xticks(range(len(bars)), [b[0] for b in bars], fontsize=8)
        for e in env:
            if "target" in e:
                value = e["target"]["value"]
                ax.axhline(value, color="#bb4444", lw=0.8, ls="--")
                ax.annotate(f"target {e['case']}", (0, value), fontsize=7, color="#bb4444", va="bottom")
        ax.set_ylabel("env steps/s")
        ax.set_title(f"env throughput, {(payload.get('env') or {}).get('scene', '')}")
        save_figure(fig, out / PLOTS[0])
        written.append(PLOTS[0])

    if "latency" in payload:
        lat = payload["latency"]
        rows = lat.get("rows", [])
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        for name in dict.fromkeys(e["predictor"] for e in rows):
            pts = sorted((e["agents"], e["median_ms"]) for e in rows if e["predictor"] == name)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
        for e in rows:
            if "target" in e:
                n, ms = e["agents"], e["target"]["value"]
                ax.scatter([n], [ms], marker="_", s=300, color="#bb4444", zorder=3)
                ax.annotate(
                    f"target {e['predictor']}",
                    (n, ms),
                    fontsize=7,
                    color="#bb4444",
                    xytext=(4, 2),
                    textcoords="offset points",
                )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("agents per call")
        ax.set_ylabel("median ms per predict call")
        ax.set_title(f"predictor latency (S = {lat.get('samples')}, {lat.get('horizon_s')} s horizon)")
        if rows:
            ax.legend(fontsize=8)
        save_figure(fig, out / PLOTS[1])
        written.append(PLOTS[1])
    return written
