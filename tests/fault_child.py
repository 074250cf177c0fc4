"""Child process of the kill tests: SIGKILLs itself at a chosen point of a training run.

    python tests/fault_child.py --kill-batch K  tiny  CKPT_DIR
    python tests/fault_child.py --kill-write K  module experiments.moving_sensor smoke --out ...

--kill-batch K: when the training loop asks for its K-th batch index set (`batch_indices`);
--kill-write K: inside the K-th atomic rename of an orbax checkpoint write (an item or the step
folder), i.e. after some of its files are on disk and before the step is committed.
`tiny` runs the tests' tiny fit (tests/faultlib.py) into CKPT_DIR; `module` runs a module as
`python -m` would. Without a kill point the run just completes.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import runpy
import signal
import sys


def _arm_batch(k: int) -> None:
    from dtrack import train
    original, calls = train.batch_indices, [0]

    def counted(*args, **kwargs):
        calls[0] += 1
        if calls[0] == k:
            os.kill(os.getpid(), signal.SIGKILL)
        return original(*args, **kwargs)

    train.batch_indices = counted


def _arm_write(k: int) -> None:
    from orbax.checkpoint._src.path import atomicity
    cls = atomicity.AtomicRenameTemporaryPath
    original, calls = cls.finalize, [0]

    def finalize(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == k:
            os.kill(os.getpid(), signal.SIGKILL)
        return original(self, *args, **kwargs)

    cls.finalize = finalize


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--kill-batch", type=int)
    parser.add_argument("--kill-write", type=int)
    parser.add_argument("what", choices=("tiny", "module"))
    parser.add_argument("rest", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    if args.kill_batch:
        _arm_batch(args.kill_batch)
    if args.kill_write:
        _arm_write(args.kill_write)
    if args.what == "tiny":
        sys.path.insert(0, str(pathlib.Path(__file__).parent))
        import faultlib
        faultlib.fit(ckpt_dir=args.rest[0])
    else:
        module, *argv = args.rest
        sys.argv = [module, *argv]
        runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
