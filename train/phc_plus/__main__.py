"""python -m train.phc_plus --config CONFIG.toml|yaml|json --out DIR [overrides]

Runs the PHC+ stages in order (train/phc_plus/__init__.py). Re-running the same command resumes:
completed stages (stages.json) are skipped, an interrupted stage continues from its latest.pt,
and a stage boundary starts the next stage. --time-limit bounds this run (the stage in progress
stops with a checkpoint and resumes next time); --stop-after STAGE ends the run after that stage.
Overrides are the fields of PHCPlusConfig as flags (--num-primitives 3, --primitive.max-samples N,
--run.num-worlds 4096, --amp.no-enabled, ...); a flag wins over the config file.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from train import distributed
from train.phc_plus.composer_stage import EXPORT_NAME, export, train_composer
from train.phc_plus.config import PHCPlusConfig, config_file_env_fields, load_config_file, stage_names
from train.phc_plus.primitive import train_primitive
from train.phc_plus.stages import StageContext, StagesRecord
from warp_sim.io_atomic import atomic_write_text


def run(cfg: PHCPlusConfig, start_time: float | None = None, given: set[str] | None = None) -> dict:
    """Run (or resume) the stages; returns stages.json's content. Under torchrun (several
    processes) every rank trains each stage together (train.runner), rank 0 alone evaluates,
    exports and writes, and every rank keeps rank 0's stages record. With --run.init-from every
    stage's env takes the file's action mapping and physics (TEACHER_CONTRACT_FIELDS) where
    ``given`` (the settings of the command line and the config file; None: those at their
    defaults) does not set them, as train.imitate does: P(0) goes on acting as it was trained."""
    start_time = time.monotonic() if start_time is None else start_time
    cfg.check()
    from train.imitate import inherit_env_contract, join_ranks

    cfg, rank = join_ranks(cfg)  # a no-op in one process
    if cfg.run.init_from:
        cfg = inherit_env_contract(cfg, rank, given, who="phc_plus")
    try:
        return _run(cfg, start_time)
    finally:
        distributed.shutdown()


def _run(cfg: PHCPlusConfig, start_time: float) -> dict:
    from train.imitate import load_training_motions

    def say(msg: str) -> None:
        if distributed.is_main():
            print(msg, flush=True)

    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    record = StagesRecord(out, cfg.num_primitives)
    record.save()
    # the config of the latest run of the command (each stage's runner keeps its own config.json)
    if distributed.is_main():
        atomic_write_text(out / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
    library = load_training_motions(cfg.motions, cfg.split, cfg.run.device)
    ctx = StageContext(cfg=cfg, out=out, library=library, record=record, process_start=start_time)

    for index, name in enumerate(stage_names(cfg.num_primitives)):
        if record.completed(name) is not None:
            say(f"[phc_plus] {name}: complete (stages.json)")
        else:
            left = ctx.time_left()
            if left is not None and left <= 0:
                say(f"[phc_plus] time limit reached before {name}; re-run to continue")
                return record.data
            done = train_composer(ctx) if name == "composer" else train_primitive(ctx, index)
            if not done:
                say(f"[phc_plus] time limit reached inside {name}; re-run to continue from its latest.pt")
                return record.data
        if name == cfg.stop_after:
            say(f"[phc_plus] stopping after {name} (--stop-after)")
            return record.data
    # e.g. removed by hand: the stages are all there to rebuild it
    if distributed.is_main() and not (out / EXPORT_NAME).exists():
        say(f"[phc_plus] wrote {export(ctx)}")
    return record.data


def parse_args(argv: list[str] | None = None) -> PHCPlusConfig:
    """--config FILE (optional) gives the base; tyro flags override it."""
    import tyro

    config, rest = _split_config(argv)
    base = load_config_file(config) if config else PHCPlusConfig()
    return tyro.cli(PHCPlusConfig, args=rest, default=base, prog="python -m train.phc_plus", description=__doc__)


def given_settings(argv: list[str] | None = None) -> set[str]:
    """The settings a command line gives: its flags, and the env fields of its --config file
    (as --env.NAME)."""
    import sys

    from train.cli import given_flags

    argv = sys.argv[1:] if argv is None else argv
    config, _ = _split_config(argv)
    given = given_flags(argv)
    if config:
        given |= {f"env.{name.replace('_', '-')}" for name in config_file_env_fields(config)}
    return given


def _split_config(argv: list[str] | None) -> tuple[str | None, list[str]]:
    """(the --config path or None, the other arguments)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", default=None)
    known, rest = pre.parse_known_args(argv)
    return known.config, rest


def main(argv: list[str] | None = None) -> dict:
    start_time = time.monotonic()  # --time-limit counts from here
    cfg = parse_args(argv)
    return run(cfg, start_time=start_time, given=given_settings(argv))


if __name__ == "__main__":
    import sys

    from train.cli import run_main

    sys.exit(run_main(main))
