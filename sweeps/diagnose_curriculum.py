"""Why a curriculum simulator loses the object: replay one finished stage's controls of a transfer under other contact
parameters (no optimisation), and probe how far its control optimisation can step along the gradient.

    python -m sweeps.diagnose_curriculum --run runs/taco --stage curriculum_08 \
        --rows 0.01 4000 1e6 0 4000 1e6 0 40000 1e7 --line-search

Reads runs/RUN/args.json and stages.pt (quasisim_transfer.py's resume file). Each row is (d_c [m], k_n [N/m, whole
hand], k_f [N/m]) with k_d and mu of the stage's own row; the stage's identified S is kept. Prints one JSON line per
row (the DESIGN §7 errors and why the object is lost: lost_frame, contact_points, grip_n), then, with --line-search,
the stage's loss along its negative gradient in the curriculum rows' knot space at each step size (root-mean-square
change per knot coordinate, m / rad), and a JSON summary as the last line.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass

import torch
import tyro

import quasisim_transfer as qt

SHOWN = ("rot_err_deg", "trans_err_cm", "mpjpe_mm", "lost_frame", "contact_points", "grip_n")


@dataclass
class Args:
    run: str
    """transfer run folder (holds args.json and stages.pt)"""
    stage: str = "curriculum_08"
    """finished stage whose controls and S are replayed"""
    rows: tuple[float, ...] = ()
    """contact parameters to replay under, flattened triples d_c k_n k_f (empty: the stage's own row only)"""
    line_search: bool = False
    """also evaluate the stage's loss along its negative gradient"""
    steps: tuple[float, ...] = (1e-5, 1e-4, 1e-3, 2e-3, 1e-2)
    """line-search step sizes (RMS change per knot coordinate); the curriculum's Adam takes ~--lr per coordinate"""


def load_stage(args: Args):
    """The transfer problem of args.run, its robot hand and point set, and the stage's entry (S applied)."""
    with open(os.path.join(args.run, "args.json")) as f:
        saved = json.load(f)
    fields = {f.name for f in dataclasses.fields(qt.Args)}
    targs = qt.Args(**{k: v for k, v in saved.items() if k in fields})
    stages = torch.load(os.path.join(args.run, "stages.pt"), weights_only=True)
    if args.stage not in stages["stage"] or "row" not in stages["stage"][args.stage]:
        done = [n for n in stages["done"] if n.startswith("curriculum_")]
        raise qt.InputError(f"--stage: {args.stage!r} is not a finished curriculum stage of {args.run} ({done})")
    prob = qt.TransferProblem(targs, qt.load_demo(targs.demo, targs.frames, mano_dir=targs.mano_dir))
    hand = qt.load_hand(targs.hand)
    body, local = qt.sample_surface_points(hand, targs.num_points, seed=targs.seed)
    entry = stages["stage"][args.stage]
    if "S_log" in entry:  # exactly the stage's S (stages.pt files made before S_log: through its values)
        prob.sim.set_S_log(entry["S_log"])
    else:
        prob.sim.set_S({k: torch.as_tensor(v, dtype=torch.float64) for k, v in entry["S"].items()})
    return prob, hand, qt.TorchFK(hand), body, local, entry


def main(args: Args) -> dict:
    if len(args.rows) % 3:
        raise qt.InputError(f"--rows: triples of d_c k_n k_f, got {len(args.rows)} numbers")
    prob, hand, fk, body, local, entry = load_stage(args)
    own, q = entry["row"], entry["q"].detach()
    triples = [args.rows[i:i + 3] for i in range(0, len(args.rows), 3)]
    rows = [own] + [dict(own, d_c=d_c, k_n=k_n, k_f=k_f) for d_c, k_n, k_f in triples]
    replays = []
    for row in rows:
        with torch.no_grad():
            _, _, res = prob.losses(hand, fk, body, local, q, None, row, "keypoints")
            m = prob.metrics(hand, fk, res["q"], res["pts"], res["out"], res["depth"], row)
        replays.append(dict(d_c=row["d_c"], k_n=row["k_n"], k_f=row["k_f"], **{k: round(m[k], 3) for k in SHOWN}))
        print(json.dumps(replays[-1]), flush=True)
    search = []
    if args.line_search:
        basis = qt.knot_basis(prob.T, prob.args.knot_every, q.dtype)
        knots = torch.zeros(basis.shape[1], q.shape[1], dtype=q.dtype, requires_grad=True)
        loss, _, _ = prob.losses(hand, fk, body, local, q + basis @ knots, None, own, "keypoints")
        loss.backward()
        direction = -knots.grad / knots.grad.norm() * knots.numel() ** 0.5  # unit RMS per coordinate
        for step in args.steps:
            with torch.no_grad():
                val, terms, _ = prob.losses(hand, fk, body, local, q + basis @ (step * direction), None, own,
                                            "keypoints")
            search.append(dict(step=step, loss=round(float(val), 5), obj=round(terms["obj"], 5)))
            print(json.dumps(search[-1]), flush=True)
        search.insert(0, dict(step=0.0, loss=round(float(loss), 5)))
    out = dict(run=args.run, stage=args.stage, replays=replays, line_search=search)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    try:
        main(tyro.cli(Args))
    except qt.InputError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
