"""One process of a tiny pretraining, for tests/test_distributed.py (run as a script).

usage: multiprocess_pretrain.py OUT STEPS [COORDINATOR NUM_PROCESSES PROCESS_ID TIMEOUT_S [DELAY_S]]

Without the last four: one process on this machine's CPU devices; with them one process of a
`jax.distributed` run whose initialisation and heartbeat time out after TIMEOUT_S, which once
joined (its backend started) waits DELAY_S seconds (default 0) before it starts the pretraining,
as a slower host would. The network is
the test-only depth-10 ResNet, which no checkpoint accepts: the model is written by orbax alone,
the same multi-process save `checkpoint.save_model` makes, without its architecture file. Writes
OUT/params-<process>.npz (this process's final variables, flattened); prints "joined" once every
process has joined the run.
"""

import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

jax.config.update("jax_platforms", "cpu")
jax.config.update("jax_cpu_collectives_implementation", "gloo")

from codeps_jax.runtime import distributed  # noqa: E402
from codeps_jax.jobs import pretrain
from codeps_jax.config import DistributedConfig, from_dict  # noqa: E402
from codeps_jax.models.resnet import TEST_DEPTH  # noqa: E402

TINY = {"seed": 3, "source": {"kind": "synthetic", "domain": "source", "num_frames": 6,
                              "height": 32, "width": 64, "seed": 0},
        "pretrain": {"batch_size": 2, "lr": 1e-4, "log_every": 1}}


def save_variables(out_dir, variables, architecture):
    tree = jax.tree.map(lambda x: np.asarray(x, np.float32), dict(variables))
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(Path(out_dir).absolute() / "model", tree, force=True)


def main(argv):
    out, steps = Path(argv[0]), int(argv[1])
    config = from_dict({**TINY, "pretrain": {**TINY["pretrain"], "steps": steps}})
    config = dataclasses.replace(config, model=dataclasses.replace(
        config.model, encoder_depth=TEST_DEPTH, pose_encoder_depth=TEST_DEPTH))
    if len(argv) > 2:
        coordinator, n, i, timeout = argv[2], int(argv[3]), int(argv[4]), int(argv[5])
        config = dataclasses.replace(config, distributed=DistributedConfig(
            enabled=True, coordinator=coordinator, num_processes=n, process_id=i,
            initialization_timeout_s=timeout, heartbeat_timeout_s=timeout))
        distributed.initialize(config.distributed)
        jax.devices()  # the backend starts when every process has sent its devices
        print("joined", flush=True)
        time.sleep(float(argv[6]) if len(argv) > 6 else 0.0)
    pretrain.save_model = save_variables
    _, variables = pretrain.pretrain(config, out, show_progress=False)
    flat = {jax.tree_util.keystr(k): v for k, v in
            jax.tree_util.tree_flatten_with_path(variables)[0]}
    np.savez(out / f"params-{jax.process_index()}.npz", **flat)
    print("done", jax.process_index(), jax.process_count(), jax.device_count(), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
