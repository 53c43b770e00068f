"""Turn the run folders of a sweep into a markdown table, a JSON summary and a plot (DESIGN.md §7, §9).

    python sweeps/aggregate.py --runs 'runs/bench__*' --out runs/bench_summary

Reads each run's mpc_track.json (the JSON last line of mpc_track.py). Writes OUT.md (one row per run, then one row
per hand x simulator x planner group with means and success rates over its clips), OUT.json and OUT.png, and prints
the groups as one JSON object on its last line. Runs of one clip and configuration with several seeds (transfer seeds:
a __tseedK part, bench_transfer.sh TRANSFER_SEEDS; MPC seeds: names ending __seedK, MPC_SEEDS) are first averaged per
clip (success: the fraction of seeds); the group then also reports runs and, per error metric, the mean over clips of
the spread (std) over seeds.
"""

from __future__ import annotations

import glob
import json
import os
import sys
from dataclasses import dataclass

import numpy as np
import tyro

METRICS = ("rot_err_deg", "trans_err_cm", "mpjpe_mm", "cd_mm", "success_s1", "success_s2", "success_s3",
           "penetration_max_mm", "penetration_mean_mm", "wall_s")
STAGES = ("transfer", "residual", "open-loop", "gradient", "sampling")
SPREAD = ("rot_err_deg", "trans_err_cm", "mpjpe_mm")  # metrics whose spread over MPC seeds is reported


@dataclass
class Args:
    runs: tuple[str, ...] = ("runs/bench__*",)
    """run folders (glob patterns) holding mpc_track.json"""
    out: str = "runs/bench_summary"
    """output prefix: OUT.md, OUT.json, OUT.png"""
    group_by: tuple[str, ...] = ("hand", "sim", "planner", "model", "set")
    """row fields that define a group (set = real | synthetic; config = the run name after PREFIX__CLIP__)"""


def _numbered(part: str, tag: str) -> bool:
    return part.startswith(tag) and part[len(tag):].isdigit()


def load_rows(patterns) -> list[dict]:
    rows = []
    for pat in patterns:
        for d in sorted(glob.glob(pat)):
            path = os.path.join(d, "mpc_track.json")
            if not os.path.isfile(path):
                continue
            with open(path) as f:
                lines = [ln for ln in f.read().splitlines() if ln.strip()]
            row = json.loads(lines[-1])
            row["run"] = os.path.basename(d.rstrip("/"))
            # sweep run names are PREFIX__CLIP__CONFIG...: the clip and the configuration it ran
            parts = row["run"].split("__")
            row["clip"] = parts[1] if len(parts) > 2 else row["run"]
            row["config"] = "__".join(parts[2:]) if len(parts) > 2 else "-"
            # the clip and configuration a run belongs to, whatever its transfer seed (a tseedK part) and MPC seed
            # (a last part seedK)
            row["case"] = "__".join(p for i, p in enumerate(parts) if not (
                (i > 1 and _numbered(p, "tseed")) or (i == len(parts) - 1 and i > 2 and _numbered(p, "seed"))))
            demo = str(row.get("demo", ""))
            row["set"] = "synthetic" if demo.startswith("synthetic:") else "real"
            row.setdefault("model", "-")
            rows.append(row)
    return rows


def group_rows(rows: list[dict], keys) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(str(r.get(k, "-")) for k in keys), []).append(r)
    out = []
    for key, rs in sorted(groups.items()):
        g = dict(zip(keys, key, strict=True))
        by_case: dict[str, list[dict]] = {}
        for r in rs:
            by_case.setdefault(r["case"], []).append(r)
        g["clips"], g["runs"] = len(by_case), len(rs)
        for m in METRICS:
            per_clip = [[float(r[m]) for r in c if r.get(m) is not None] for c in by_case.values()]
            per_clip = [v for v in per_clip if v]
            # for success_*: the fraction of clips (of seeds within a clip)
            g[m] = float(np.mean([np.mean(v) for v in per_clip])) if per_clip else None
            if m in SPREAD and any(len(v) > 1 for v in per_clip):
                g[f"{m}_seed_std"] = float(np.mean([np.std(v) for v in per_clip if len(v) > 1]))
        for s in STAGES:
            vals = [float(r["stage_wall_s"][s]) for r in rs if s in r.get("stage_wall_s", {})]
            if vals:
                g[f"wall_s_{s}"] = float(np.mean(vals))
        ol = [r for r in rs if "improvement_vs_open_loop" in r]
        for m in ("rot_err_deg", "trans_err_cm", "mpjpe_mm"):
            if ol:
                g[f"open_loop_{m}"] = float(np.mean([r["open_loop"][m] for r in ol]))
        if ol:
            for m in ("success_s1", "success_s2", "success_s3"):
                g[f"open_loop_{m}"] = float(np.mean([r["open_loop"][m] for r in ol]))
        if "replay_max_abs_err" in rs[0]:
            g["replay_max_abs_err"] = float(max(r.get("replay_max_abs_err", 0.0) for r in rs))
        out.append(g)
    return out


def fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def markdown(rows: list[dict], groups: list[dict], keys) -> str:
    cols = ["clip", "config", "hand", "sim", "planner", *METRICS, "replay_max_abs_err"]
    lines = ["## Per clip", "", "| " + " | ".join(cols) + " | stage wall-clock (s) |",
             "|" + "---|" * (len(cols) + 1)]
    for r in rows:
        stages = ", ".join(f"{s} {r['stage_wall_s'][s]:.0f}" for s in STAGES if s in r.get("stage_wall_s", {}))
        lines.append("| " + " | ".join(fmt(r.get(c)) for c in cols) + f" | {stages} |")
    gcols = [*keys, "clips", *METRICS]
    extra = sorted({k for g in groups for k in g} - set(gcols))
    lines += ["", "## Groups (means over clips; success = fraction of clips)", "",
              "| " + " | ".join(gcols + extra) + " |", "|" + "---|" * (len(gcols) + len(extra))]
    for g in groups:
        lines.append("| " + " | ".join(fmt(g.get(c)) for c in gcols + extra) + " |")
    return "\n".join(lines) + "\n"


def plot(path: str, groups: list[dict], keys) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = ("rot_err_deg", "trans_err_cm", "mpjpe_mm", "success_s3")
    labels = ["/".join(str(g[k]) for k in keys if g.get(k) not in (None, "-")) for g in groups]
    fig, axes = plt.subplots(1, len(shown), figsize=(4 * len(shown), 0.5 * len(groups) + 2.2))
    for ax, m in zip(axes, shown, strict=True):
        ax.barh(np.arange(len(groups)), [g.get(m) or 0.0 for g in groups])
        ax.set_yticks(np.arange(len(groups)), labels if ax is axes[0] else [""] * len(groups), fontsize=7)
        ax.set_title(m, fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(args: Args) -> dict:
    rows = load_rows(args.runs)
    if not rows:
        print(f"error: no mpc_track.json under {list(args.runs)}", file=sys.stderr)
        sys.exit(2)
    keys = list(args.group_by)
    groups = group_rows(rows, keys)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out + ".md", "w") as f:
        f.write(markdown(rows, groups, keys))
    with open(args.out + ".json", "w") as f:
        json.dump({"groups": groups, "clips": rows}, f, indent=1)
    plot(args.out + ".png", groups, keys)
    out = {"groups": groups, "clips": len({r["clip"] for r in rows}), "runs": len(rows), "table": args.out + ".md"}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
