"""Human-to-robot manipulation transfer, stages 1-2: demonstrations, hands, metrics, and the differentiable
parameterized quasi-physical simulator with its physics curriculum (QuasiSim, seed A.2-A.3, C.3; DESIGN.md §3-§5, §7).

    python quasisim_transfer.py --demo synthetic:lift:box --hand shadow --run-name lift_box
    python quasisim_transfer.py --list-demos
    python quasisim_transfer.py --demo ../shared/data/taco/20231104_017.pkl --export-demo taco.npz

Writes runs/<run>/transfer.pt, the input of residual_train.py and mpc_track.py.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import tyro


@dataclass
class Args:
    # ---- run (H-sim) ----
    run_name: str | None = None
    """output folder name under runs/ (default: CleanRL-style quasisim_transfer__<exp>__<seed>__<time>)"""
    seed: int = 0
    """random seed (numpy and torch)"""

    # ---- demonstration (H-data) ----
    demo: str = "synthetic:lift:box"
    """demo-v1 .npz, a DexMV folder, a TACO .pkl, a MediaPipe .pkl, or synthetic:TASK:OBJECT"""
    frames: str | None = None
    """window START:END of the demo's frames (python slice semantics)"""

    # ---- hand (H-hands) ----
    hand: str = "shadow"
    """robot hand: shadow | eyesight | human"""

    # ---- simulator and curriculum (H-sim) ----


# ==== DEMONSTRATIONS ====


# ==== HANDS ====


# ==== SYNTHETIC DEMOS ====


# ==== METRICS ====


# ==== QUASI-PHYSICAL SIMULATOR ====


# ==== TRANSFER STAGES ====


# ==== PICTURES ====


# ==== MAIN ====


def main(args: Args) -> dict:
    raise NotImplementedError("transfer stages not built yet")


if __name__ == "__main__":
    main(tyro.cli(Args))
