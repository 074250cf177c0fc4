"""Child process of tests/test_distributed.py: the tiny data-parallel fit on this process's devices.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/distributed_child.py \
        single OUT CKPT
    python tests/distributed_child.py multi OUT CKPT --coordinator 127.0.0.1:PORT \
        --num-processes 2 --process-id K --devices 2

`single` runs `fit` on every device of this process (the device count comes from XLA_FLAGS, which
must be set before jax starts: hence a child), `steps` into OUT.npz and `half` into CKPT, and
tries a batch size the device count does not divide. `multi` joins a multi-process run first
(gloo CPU collectives, `--devices` CPU devices per process) and trains `steps` into CKPT. The
problem is a linear regression with key-driven noise and a validation set whose last batch is
short, small enough to train in a second.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np

W_TRUE = np.array([1.0, -2.0, 0.5], np.float32)
N_TRAIN, N_VAL = 32, 10  # validation batches of 4: the last one (2) is short


def make_data(seed=0):
    """`make_batch` of y = x . W_TRUE; every batch also carries unbatched leaves (a scale and a
    weight vector shared by all examples), which are replicated, not split."""
    rng = np.random.default_rng(seed)
    data = {"train": rng.normal(size=(N_TRAIN, 3)).astype(np.float32),
            "val": rng.normal(size=(N_VAL, 3)).astype(np.float32)}

    def make_batch(split, indices):
        x = data[split][indices]
        return {"x": x, "y": (x @ W_TRUE).astype(np.float32), "scale": np.float32(1.0),
                "weights": np.full(5, 0.2, np.float32)}

    return make_batch


def loss_fn(params, batch, key):
    import jax
    import jax.numpy as jnp
    pred = batch["x"] @ params["w"] + params["b"]
    err = pred + 1e-3 * jax.random.normal(key, pred.shape) - batch["y"]
    return batch["scale"] * jnp.sum(batch["weights"]) * jnp.mean(err ** 2), {"mae": jnp.mean(jnp.abs(err))}


def init_params():
    import jax.numpy as jnp
    return {"w": jnp.zeros(3, jnp.float32), "b": jnp.zeros((), jnp.float32)}


def config(steps=12):
    from dtrack import train
    return train.TrainConfig(steps=steps, batch_size=4, optimizer="adam", learning_rate=0.2,
                             eval_every=4, patience=None, ckpt_every=6, log_every=2, seed=3)


def run(steps=12, ckpt_dir=None, devices=None, **changes):
    from dtrack import train
    cfg = dataclasses.replace(config(steps), **changes)
    return train.fit(init_params(), loss_fn, make_data(), N_TRAIN, N_VAL, cfg,
                     ckpt_dir=ckpt_dir, progress=False, devices=devices)


def save(path, result, **extra):
    """`path`.npz: the params and history of `result`; `path`.json: its device count and
    `extra`."""
    import jax
    arrays = {f"params/{k}": np.asarray(jax.device_get(v)) for k, v in result.params.items()}
    arrays.update({f"history/{k}": v for k, v in result.history.items()})
    np.savez(f"{path}.npz", **arrays)
    with open(f"{path}.json", "w") as f:
        json.dump({"n_devices": result.n_devices, "steps_run": result.steps_run, **extra}, f)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("mode", choices=("single", "multi"))
    parser.add_argument("out")
    parser.add_argument("ckpt")
    parser.add_argument("--coordinator")
    parser.add_argument("--num-processes", type=int)
    parser.add_argument("--process-id", type=int)
    parser.add_argument("--devices", type=int, default=2)
    args = parser.parse_args()
    import jax
    if args.mode == "multi":
        jax.config.update("jax_num_cpu_devices", args.devices)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        result = run(ckpt_dir=args.ckpt)
        save(args.out, result, process_index=jax.process_index(),
             process_count=jax.process_count(), local_devices=jax.local_device_count())
        return
    try:
        run(batch_size=3)
        error = None
    except ValueError as err:
        error = str(err)
    half = run(steps=6, ckpt_dir=args.ckpt)
    save(args.out, run(), batch_error=error, half_steps=half.steps_run,
         devices=jax.device_count())


if __name__ == "__main__":
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    main()
