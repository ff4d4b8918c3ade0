"""Scale scenarios: rings of 10 agents stacked 2 m apart, the pattern of configs/ring20.yaml
carried to any number of layers.

    .venv/bin/python -m tools.stacked_rings 3 > configs/ring30.yaml

Layer L (0-based) is a ring of radius 4 m at z = 3 + 2 L, turned by 18 degrees on odd layers
(staggered). Each agent sees its ring neighbours at 1 and 2 steps and the two agents of the next
layer nearest to it in angle (ring20's graph for 2 layers: 30 edges per ring + 20 between
rings). Leaders: agent 1 (layer 0, the paper trajectory with bumps) and agent 6 of the top layer
(opposite side, without bumps). Followers start 0.2-0.6 m from their places in a random
direction (seeded: the same file for the same arguments). The conditions are ring20's: the PX4
plant, the disturbance suite and camera bearings with the recommended gains.

``ring_raw(layers)`` returns the scenario as a dict (what the benchmarks fly);
``ring_yaml(layers)`` the file's text.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

PER_RING = 10
RADIUS_M = 4.0
Z0_M, DZ_M = 3.0, 2.0
CONDITIONS = [
    "conditions/px4-plant.yaml",
    "conditions/disturbances.yaml",
    "conditions/camera.yaml",
    "control/camera-px4.yaml",
]


def _place(layer: int, k: int) -> list[float]:
    a = math.radians(36.0 * k + (18.0 if layer % 2 else 0.0))
    p = [RADIUS_M * math.cos(a), RADIUS_M * math.sin(a), Z0_M + DZ_M * layer]
    return [round(v, 2) + 0.0 for v in p]  # + 0.0: no "-0.0" in the file


def _edges(layers: int) -> list[list[int]]:
    def vid(layer: int, k: int) -> int:
        return layer * PER_RING + k % PER_RING + 1

    out: set[tuple[int, int]] = set()
    for layer in range(layers):
        for k in range(PER_RING):
            for step in (1, 2):
                a, b = vid(layer, k), vid(layer, k + step)
                out.add((min(a, b), max(a, b)))
            if layer + 1 < layers:
                # the next layer is turned by +18 degrees (odd) or back (even): its two agents
                # nearest in angle are k-1 and k (next layer odd) or k and k+1 (next layer even)
                near = (k - 1, k) if (layer + 1) % 2 else (k, k + 1)
                for j in near:
                    a, b = vid(layer, k), vid(layer + 1, j)
                    out.add((min(a, b), max(a, b)))
    return [list(e) for e in sorted(out)]


def ring_raw(layers: int, seed: int = 1, conditions_dir: Path | None = None) -> dict[str, Any]:
    """The scenario of ``layers`` stacked rings (10 agents each) as a dict; its conditions
    relative to configs/ (as in the file), or under ``conditions_dir`` (absolute, for a
    scenario written elsewhere)."""
    if layers < 1:
        raise ValueError(f"layers: must be >= 1, got {layers}")
    n = layers * PER_RING
    rng = np.random.default_rng(seed)
    leaders = {1: True, (layers - 1) * PER_RING + 6: False}  # id -> bumps
    agents: list[dict[str, Any]] = []
    for layer in range(layers):
        for k in range(PER_RING):
            vid = layer * PER_RING + k + 1
            desired = _place(layer, k)
            a: dict[str, Any] = {"id": vid}
            if vid in leaders:
                a.update(
                    role="leader",
                    initial=list(desired),
                    desired=desired,
                    trajectory={"kind": "paper", "bumps": leaders[vid]},
                )
            else:
                d = rng.normal(size=3)
                d *= rng.uniform(0.2, 0.6) / float(np.linalg.norm(d))
                initial = [round(p + float(q), 2) + 0.0 for p, q in zip(desired, d, strict=True)]
                a.update(role="follower", initial=initial, desired=desired)
            agents.append(a)
    return {
        "version": 1,
        "name": f"ring{n}",
        "fleet": f"ring{n}",
        "seed": seed,
        "duration_s": 100.0,
        "metric_window_s": [15.0, 100.0],
        "conditions": [str(conditions_dir / c) if conditions_dir else c for c in CONDITIONS],
        "rates": {"physics_hz": 250.0, "control_hz": 50.0, "sensing_hz": 50.0},
        "spawn": "airborne",
        "agents": agents,
        "graph": {"edges": _edges(layers)},
        "controller": {
            "kind": "sta",
            "sta": {
                "xy": {"k0": 0.15, "k1": 0.9, "k2": 0.0015},
                "z": {"k0": 0.8, "k1": 1.0, "k2": 0.0012},
            },
            "pd": {"xy": {"k0": 5.12, "k1": 8.7}, "z": {"k0": 4.12, "k1": 7.7}},
            "limits": {"accel_max_m_s2": 6.0, "tilt_max_deg": 35.0},
        },
        "estimator": {"kind": "input_kalman"},
        "safety": {"min_separation_m": 0.5},
    }


def ring_yaml(layers: int, seed: int = 1) -> str:
    n = layers * PER_RING
    head = (
        f"# {n} agents: {layers} rings of 10 stacked 2 m apart (radius 4 m, odd rings turned by\n"
        "# 18 deg; ring neighbours at 1 and 2 steps, the 2 nearest agents of the next ring).\n"
        "# Generated by `python -m tools.stacked_rings "
        f"{layers}` (do not edit by hand): the scale scenario of\n"
        "# benchmarks/bench_stack_scale.py, with ring20's conditions (PX4 plant, disturbances,\n"
        "# camera bearings, the recommended gains). Not used for tuning.\n"
    )
    body = yaml.safe_dump(ring_raw(layers, seed), sort_keys=False, default_flow_style=None)
    return head + body


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("layers", type=int, help="rings of 10 agents (3 → 30 agents)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    sys.stdout.write(ring_yaml(args.layers, args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
