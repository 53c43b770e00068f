"""Thesis-style curves from a sweep's run folders: one line per configuration (mean over seeds, min-max band), a PNG
per TensorBoard tag, and a markdown table of the runs' final result.json figures.

    python sweeps/plot_thesis.py runs/thesis_controllers --tags charts/mean_reward charts/success_rate

Run folders are grouped by name: `<config>__<seed>` (the sweeps name them so). Last line: one JSON object (the
table's rows), also written to <sweep>/summary.json.
"""

from __future__ import annotations

import json
import pathlib
import sys
from dataclasses import dataclass, field

import matplotlib
import numpy as np
import tyro
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


@dataclass
class Args:
    sweep: tyro.conf.Positional[str]
    """folder holding the sweep's run folders (e.g. runs/thesis_obs)"""
    tags: list[str] = field(default_factory=lambda: ["charts/mean_reward", "charts/success_rate"])
    """TensorBoard scalars to plot, one PNG each"""
    out: str | None = None
    """PNG prefix (default: <sweep>/curves)"""
    points: int = 200
    """points of the common step grid the seeds are interpolated onto"""


def load_scalars(run: pathlib.Path, tag: str) -> tuple[np.ndarray, np.ndarray] | None:
    files = sorted(run.glob("events.out.tfevents.*"))
    if not files:
        return None
    steps, values = [], []
    for f in files:  # a resumed run writes a second events file
        ea = EventAccumulator(str(f), size_guidance={"scalars": 0})
        ea.Reload()
        if tag in ea.Tags()["scalars"]:
            for e in ea.Scalars(tag):
                steps.append(e.step)
                values.append(e.value)
    if not steps:
        return None
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], np.asarray(values)[order]


def main(args: Args) -> dict:
    sweep = pathlib.Path(args.sweep)
    runs = sorted(p for p in sweep.iterdir() if p.is_dir() and list(p.glob("events.out.tfevents.*"))) \
        if sweep.is_dir() else []
    if not runs:
        print(f"error: no run folders with TensorBoard events under {sweep}", file=sys.stderr)
        sys.exit(2)
    groups: dict[str, list[pathlib.Path]] = {}
    for r in runs:
        groups.setdefault(r.name.rsplit("__", 1)[0], []).append(r)
    prefix = pathlib.Path(args.out) if args.out else sweep / "curves"
    pngs = []
    for tag in args.tags:
        fig, ax = plt.subplots(figsize=(7, 4))
        for name, members in groups.items():
            curves = [c for c in (load_scalars(r, tag) for r in members) if c is not None]
            if not curves:
                continue
            hi = min(c[0][-1] for c in curves)
            grid = np.linspace(max(c[0][0] for c in curves), hi, args.points)
            ys = np.stack([np.interp(grid, s, v) for s, v in curves])
            ax.plot(grid, ys.mean(0), label=f"{name} (n={len(curves)})")
            ax.fill_between(grid, ys.min(0), ys.max(0), alpha=0.2)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(tag)
        ax.set_title(f"{sweep.name}: {tag}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        png = prefix.parent / f"{prefix.name}_{tag.replace('/', '_')}.png"
        fig.savefig(png, dpi=120)
        plt.close(fig)
        pngs.append(str(png))
    rows = []
    for name, members in groups.items():
        res = [json.loads((r / "result.json").read_text()) for r in members if (r / "result.json").is_file()]
        row = dict(config=name, runs=len(members), finished=len(res))
        for k in ("success_rate", "mean_return", "sps", "env_steps", "wall_s"):
            vals = [x[k] for x in res if k in x]
            if vals:
                row[k] = float(np.mean(vals))
                row[f"{k}_min"], row[f"{k}_max"] = float(np.min(vals)), float(np.max(vals))
        rows.append(row)
    table = ["| config | runs | success_rate (min-max) | mean_return | sps | env_steps | wall_s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if "success_rate" in r:
            table.append(f"| {r['config']} | {r['finished']}/{r['runs']} | {r['success_rate']:.2f} "
                         f"({r['success_rate_min']:.2f}-{r['success_rate_max']:.2f}) | {r['mean_return']:.1f} | "
                         f"{r['sps']:.0f} | {r['env_steps']:.0f} | {r['wall_s']:.0f} |")
        else:
            table.append(f"| {r['config']} | 0/{r['runs']} | - | - | - | - | - |")
    (sweep / "summary.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))
    out = dict(sweep=str(sweep), pngs=pngs, rows=rows)
    (sweep / "summary.json").write_text(json.dumps(out, indent=1, sort_keys=True))
    print(json.dumps(out, sort_keys=True))
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
