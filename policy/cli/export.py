"""``policy-export``: write the package's shipped DQN weights from a checkpoint, and with ``--card``
their model card (:mod:`policy.release.shipped`, :mod:`policy.release.card`).

    policy-export --checkpoint RUN/stop.pt --run RUN --eval RUN/eval [--out FILE] [--card CARD]

The last step of the chain that makes the shipped policy (data_cards/dqn-cpu.md). Without
``--out`` it writes the package's own ``policy/nets/weights/dqn-cpu.pt``. Exit status 1 for a
checkpoint, run or evaluation folder that cannot be read, or an output that cannot be written
(a full disk: the file named) (chid.cli's rule). Each file is written whole or not at all: a
failed write leaves the one before it.
"""
from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

from chid.cli import OneLineParser, check_out, closing_line, fail
from chid.config import to_dict
from chid.files import os_error_line
from policy.nets.checkpoint import (SHIPPED, SHIPPED_NAME, load_gap_stop, load_nets,
                                    load_separation, read_checkpoint)
from policy.release.shipped import export, write_card


def get_args_parser() -> OneLineParser:
    p = OneLineParser(prog="policy-export", description="Write the package's shipped DQN weights "
                                                        "from a policy-train checkpoint.")
    p.add_argument("--checkpoint", required=True,
                   help="DQN checkpoint (policy-fit-stop's RUN/stop.pt, or a policy-train one)")
    p.add_argument("--run", help="its policy-train folder (for the training summary)")
    p.add_argument("--eval", help="its policy-eval folder (for the recorded results)")
    p.add_argument("--out", default=str(SHIPPED),
                   help="default: the package's policy/nets/weights/" + SHIPPED_NAME)
    p.add_argument("--card", help="also write the model card here (e.g. data_cards/dqn-cpu.md), "
                                  "with the run's curves.png beside it as <card>-curves.png")
    return p


def export_main(argv=None) -> int:
    """policy-export; the exit status (the module docstring)."""
    prog = "policy-export"
    argv = sys.argv[1:] if argv is None else list(argv)
    p = get_args_parser()
    args = p.parse_args(argv)
    if args.out == p.get_default("out"):
        Path(args.out).parent.mkdir(exist_ok=True)         # the package's weights/ folder
    for flag, path in (("--out", args.out), ("--card", args.card)):
        problem = path and check_out(flag, path, "file")
        if problem:
            return fail(prog, problem)
    t0 = time.perf_counter()
    try:
        export(args.checkpoint, args.out, args.run, args.eval)
        if args.card:
            write_card(args.out, args.card, args.run, shlex.join([prog, *argv]))
    except OSError as e:                      # a full disk
        return fail(prog, os_error_line(e))
    except ValueError as e:                   # CheckpointError is a ValueError
        return fail(prog, str(e))
    state = read_checkpoint(args.out)
    config, separation = load_nets(args.out, state=state)[0], load_separation(args.out, state=state)
    gaps = load_gap_stop(args.out, state)
    stop = (f"gap stop {gaps.clearance * 100:.2f} cm" if gaps is not None
            else f"stop_q {config.preset.dqn.stop_q:.4f}" if separation is None
            else f"SeparationNet stop_p {separation[1]:.4f}")
    detail = (f"{Path(args.out).stat().st_size / 1e6:.2f} MB: preset {config.preset_name}, "
              f"{to_dict(config)['preset']['qnet']['trunk']} trunk, reward {config.reward}, "
              f"{stop}" + (f"; card -> {args.card}" if args.card else ""))
    print(closing_line(1, "checkpoint", time.perf_counter() - t0, args.out, detail),
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(export_main())
