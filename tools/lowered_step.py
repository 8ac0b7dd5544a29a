"""The sha256 of the update step's lowered StableHLO for every shipped config.

  python tools/lowered_step.py --json before.json
  python tools/lowered_step.py --json after.json --compare before.json

A change meant to leave the method's program alone (a refactor, a move of code) must leave every
hash unchanged. Nothing is compiled or run: the step is traced and lowered from the shapes of the
train state and of the batch at each config's own sizes (the embedded world's configs at their
sizes; the real datasets' configs at the sizes they name). The persistent compilation cache and
the stored programs are off, so the hash is that of the plain jitted step.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "codeps_jax" / "configs"


def lowered_text(config) -> str | None:
    """The update step's StableHLO text for `config` (None where the config makes no update)."""
    from codeps_jax.jobs.pretrain import build_net
    from codeps_jax.method.state import make_optimizer
    from codeps_jax.online import batches
    from codeps_jax.online.run import fresh_state, stage_update_step, stages_of

    if not config.adapt.updates or config.method == "pretrain":
        return None
    net, tx = build_net(config), make_optimizer(config.adapt.lr)
    hw_t = config.target.hw or (32, 64)
    hw_s = (config.source.hw or (32, 64)) if config.adapt.batch.source_replay else (1, 1)
    step = stage_update_step(config, net, tx, stages_of(config)[0])
    state = jax.eval_shape(lambda v: fresh_state(config, tx, v), net.abstract_variables())
    batch = batches.abstract_batch(batches.batch_spec(config, hw_t, hw_s))
    return step.lower(state, batch).as_text()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write {config: sha256} here")
    ap.add_argument("--compare", help="a JSON written before: exit 1 when a hash differs")
    ap.add_argument("--only", nargs="*", help="these configs (names as printed) instead of all")
    args = ap.parse_args(argv)
    from codeps_jax.config import load_config

    jax.config.update("jax_enable_compilation_cache", False)
    hashes = {}
    for path in sorted(CONFIGS.rglob("*.yaml")):
        name = str(path.relative_to(CONFIGS))
        if args.only and name not in args.only:
            continue
        text = lowered_text(load_config(path))
        hashes[name] = None if text is None else hashlib.sha256(text.encode()).hexdigest()
        print(f"{name}: {hashes[name]}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(hashes, indent=1, sort_keys=True) + "\n")
    if args.compare:
        before = json.loads(Path(args.compare).read_text())
        names = set(hashes) if args.only else set(before) | set(hashes)
        differ = sorted(k for k in names if before.get(k) != hashes.get(k))
        print("identical" if not differ else f"differ: {', '.join(differ)}")
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
