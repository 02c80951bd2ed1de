"""The seed's ablation tables at our scale, one command each: every row trained with the same
sample budget, evaluated on the train and test splits, and written as one table.

    python -m eval.ablations phc --motions motions.npz --out runs/abl_phc --samples 300000000 \\
        --device cuda:0 --time-limit 3500 [--extra "--num-worlds 8192"]
    python -m eval.ablations pulse --teacher checkpoints/imitator/policy.safetensors --motions motions.npz \\
        --out runs/abl_pulse --samples 300000000 --device cuda:0 --time-limit 3500

Tables:

- ``phc`` (seed Table 2, one primitive P(0)): ``silu-progressive`` (hard-negative mining
  updated during training), ``silu-fixed`` (no mining: every clip at its own weight),
  ``relu-progressive``. The trainer is train.imitate with AMP on, as PHC+'s primitives train
  (train.phc_plus), so the rows differ in the ablated switch alone.
- ``pulse`` (seed C.2 / C.3): ``vae`` (PULSE), ``sphere`` and ``vq`` (64-d, 8 parts, 64
  codes) distilled from --teacher with train.distill_pulse, and ``no-distill`` (the same
  networks trained with PPO alone, train.pulse_scratch). Each row also rolls out random
  latents (eval.generate's sampler, from frame 0 of --gen-clip, --gen-worlds worlds, --gen-seconds s) and
  reports how long the humanoid stays up, the jitter (mean |joint acceleration|, which the seed
  says a quantised latent raises) and the diversity of the root paths. The seed judges
  coherent motion by eye; these are the numbers that stand in for it.

Every stage is resumable. A row trains until its latest.pt holds --samples: the command
resumes the row's run, or starts it. Then it writes eval_train.json, eval_test.json and, for
``pulse``, generate.json. A stage whose file was made from the row's current checkpoint is
skipped (each file records the checkpoint's samples; a row trained further is evaluated again). --time-limit bounds the whole
command: the running trainer gets what is left (it stops with a checkpoint), and an evaluation
starts only while more than --eval-reserve seconds remain. Running the same command again
continues where it stopped, so the table can grow over several device calls. At the end it
writes table.md and table.json with the rows that are complete so far.

The distilled rows train in the teacher's env (train.distill_pulse takes the teacher's action
mode, goal form and the other settings its actions depend on), and the no-distill row is given
the same settings as overrides. --extra is a string of overrides for every row's trainer
(shlex-split, after the row's own, so it wins): e.g. "--num-worlds 8192 --ppo.horizon 32". --distill-extra and --scratch-extra reach
one trainer only (the pulse table uses two). --rows picks a subset of the rows.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shlex
import sys
import time

# (row name, trainer, the row's own overrides); progressive rows add the mining switches
PHC_AMP = ["--amp.enabled"]  # PHC+'s primitives train with AMP (train/phc_plus/config.py)
PHC_ROWS = (
    ("silu-progressive", "imitate", PHC_AMP + ["--network.activation", "silu"], True),
    ("silu-fixed", "imitate", PHC_AMP + ["--network.activation", "silu"], False),
    ("relu-progressive", "imitate", PHC_AMP + ["--network.activation", "relu"], True),
)
PULSE_ROWS = (
    ("vae", "distill", ["--net.latent", "vae"], True),
    ("sphere", "distill", ["--net.latent", "sphere"], True),
    ("vq", "distill", ["--net.latent", "vq", "--net.latent-dim", "64", "--net.vq-partitions", "8",
                       "--net.vq-codebook-size", "64"], True),
    ("no-distill", "scratch", [], True),
)
TABLES = {"phc": PHC_ROWS, "pulse": PULSE_ROWS}
METRICS = ("succ", "e_g_mpjpe", "e_mpjpe", "e_acc", "e_vel")


def checkpoint_samples(path: pathlib.Path) -> int:
    """The sample count a trainer's checkpoint records (0 when there is none)."""
    import torch

    if not path.is_file():
        return 0
    ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    return int(ckpt.get("samples", 0)) if isinstance(ckpt, dict) else 0


def stage_samples(path: pathlib.Path) -> int | None:
    """The checkpoint samples an evaluation file was made from (None: no file, or unstamped)."""
    if not path.is_file():
        return None
    value = json.loads(path.read_text()).get("ckpt_samples")
    return None if value is None else int(value)


def stamp_samples(path: pathlib.Path, samples: int) -> None:
    """Record in an evaluation file the checkpoint samples it was made from."""
    from eval.imitation import write_json_atomic

    write_json_atomic(str(path), {**json.loads(path.read_text()), "ckpt_samples": int(samples)})


def trainer_argv(args, trainer: str, own: list[str], progressive: bool, run_dir: pathlib.Path,
                 seconds_left: float | None) -> list[str]:
    """The trainer's command line of a row (seconds_left None: no time limit)."""
    argv = ["--motions", args.motions, "--out", str(run_dir), "--device", args.device,
            "--max-samples", str(args.samples)]
    if seconds_left is not None:
        argv += ["--time-limit", str(max(1.0, seconds_left))]
    if trainer == "distill":
        argv += ["--teacher", args.teacher]
    if trainer == "scratch":  # the same env as the distilled rows, which take the teacher's
        argv += getattr(args, "teacher_env_flags", [])
    if progressive:
        argv += ["--mining.enabled", "--eval-every", str(args.eval_every)]
    if (run_dir / "latest.pt").is_file():
        argv.append("--resume")
    argv += own + shlex.split(args.extra)
    argv += shlex.split({"distill": args.distill_extra, "scratch": args.scratch_extra}.get(trainer, ""))
    return argv


def train_row(trainer: str, argv: list[str]) -> None:
    if trainer == "imitate":
        from train import imitate as module
    elif trainer == "distill":
        from train import distill_pulse as module
    else:
        from train import pulse_scratch as module
    module.main(argv)


def evaluate_row(args, ckpt: pathlib.Path, split: str, out: pathlib.Path) -> None:
    from eval import imitation

    imitation.main(["--ckpt", str(ckpt), "--motions", args.motions, "--split", split, "--device", args.device,
                    "--worlds", str(args.eval_worlds), "--out", str(out)])


def start_clip(motions: str, spec: str) -> tuple[int, str]:
    """(index, name) of the clip --gen-clip names (eval.generate.resolve_clip)."""
    from eval.generate import resolve_clip

    try:
        return resolve_clip(motions, spec, "--gen-clip")
    except ValueError as e:
        raise SystemExit(str(e)) from None


def generate_row(args, ckpt: pathlib.Path, out: pathlib.Path) -> None:
    """Random latents from frame 0 of the --gen-clip clip: eval.generate's statistics, no USD or
    video."""
    from eval.generate import generate, generation_stats
    from eval.imitation import write_json_atomic
    from train.pulse import load_pulse

    model = load_pulse(ckpt, args.device)
    clip, name = args.gen_start
    run = generate(model, args.motions, args.gen_seconds, args.seed, args.gen_worlds, 1.0, "standing", clip,
                   args.device, model_name=str(ckpt))
    stats = generation_stats(run["body_pos"], run["joint_vel"], run["dt"], run["diverged_step"])
    write_json_atomic(str(out), {"seconds": args.gen_seconds, "worlds": args.gen_worlds, "seed": args.seed,
                                 "start_clip": name, "latent": str(model.meta.get("latent", "vae")), **stats})


def generate_settings_changed(args, path: pathlib.Path) -> bool:
    """Whether a row's generate.json was made from another start clip, length or worlds than
    this command's (a file from before the start clip was recorded: clip 0)."""
    if not path.is_file():
        return False
    made = json.loads(path.read_text())
    return (made.get("start_clip", args.clip0_name) != args.gen_start[1]
            or made.get("seconds") != args.gen_seconds or made.get("worlds") != args.gen_worlds)


def _has_split(motions: str, split: str) -> bool:
    from warp_sim.data.library import MotionData, split_code

    return bool((MotionData.load(motions).clip_split == split_code(split)).any())


def row_record(run_dir: pathlib.Path, name: str) -> dict:
    """What the table shows of one row (None where a stage has not run)."""
    rec: dict = {"row": name, "samples": checkpoint_samples(run_dir / "latest.pt")}
    for split in ("train", "test"):
        path = run_dir / f"eval_{split}.json"
        summary = json.loads(path.read_text())["summary"] if path.is_file() else None
        rec[split] = {k: summary.get(k) for k in METRICS} if summary else None
    path = run_dir / "generate.json"
    if path.is_file():
        gen = json.loads(path.read_text())
        worlds = gen["per_world"]
        mean = lambda key: sum(w[key] for w in worlds) / len(worlds)  # noqa: E731
        rec["generate"] = {"seconds": gen["seconds"], "seconds_up_mean": mean("seconds_up"),
                           "joint_acc_mean": mean("joint_acc_mean"), "diversity_root_m": gen.get("diversity_root_m")}
    return rec


def _cell(x, scale=1.0, spec=".1f"):
    return "-" if x is None else format(x * scale, spec)


def format_table(table: str, records: list[dict]) -> str:
    head = "| row | samples | " + " | ".join(f"{s} {m}" for s in ("train", "test") for m in
                                            ("Succ %", "E_g-mpjpe", "E_mpjpe", "E_acc", "E_vel")) + " |"
    if table == "pulse":
        head += " random z: s up | jitter rad/s^2 | diversity m |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in records:
        cells = [r["row"], f"{r['samples']:.3g}"]
        for split in ("train", "test"):
            m = r[split] or {}
            cells += [_cell(m.get("succ"), 100.0)] + [_cell(m.get(k)) for k in METRICS[1:]]
        if table == "pulse":
            g = r.get("generate") or {}
            cells += [_cell(g.get("seconds_up_mean")), _cell(g.get("joint_acc_mean")),
                      _cell(g.get("diversity_root_m"), spec=".2f")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m eval.ablations", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table", choices=sorted(TABLES))
    p.add_argument("--motions", required=True, help="motion cache (.npz)")
    p.add_argument("--out", required=True, help="directory: one run directory per row, table.md, table.json")
    p.add_argument("--samples", type=lambda v: int(float(v)), required=True,
                   help="training samples of every row (1e8 is read as 100000000)")
    p.add_argument("--teacher", default="", help="pulse table: the frozen imitator distilled")
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--time-limit", type=float, default=0.0, help="seconds for the whole command (0: none)")
    p.add_argument("--eval-reserve", type=float, default=60.0,
                   help="an evaluation starts only with more than this many seconds left")
    p.add_argument("--eval-every", type=int, default=25, help="iterations between the mining evaluations")
    p.add_argument("--eval-worlds", type=int, default=512)
    p.add_argument("--gen-worlds", type=int, default=8)
    p.add_argument("--gen-seconds", type=float, default=20.0)
    p.add_argument("--gen-clip", default="0",
                   help="the random-latent rollouts start from frame 0 of this clip: an index, or a part of its "
                        "name (the first clip that has it); a still pose shows little of a prior, a walking "
                        "start shows whether it keeps moving (e.g. walk_normal_001)")
    p.add_argument("--seed", type=int, default=0, help="the random-latent rollouts' seed")
    p.add_argument("--rows", default="", help="comma-separated subset of the table's rows")
    p.add_argument("--extra", default="", help="overrides for every row's trainer")
    p.add_argument("--distill-extra", default="", help="overrides for train.distill_pulse rows only")
    p.add_argument("--scratch-extra", default="", help="overrides for train.pulse_scratch rows only")
    return p.parse_args(argv)


def main(argv=None) -> list[dict]:
    t0 = time.monotonic()
    args = parse_args(argv)
    rows = TABLES[args.table]
    if args.rows:
        wanted = args.rows.split(",")
        unknown = sorted(set(wanted) - {r[0] for r in rows})
        if unknown:
            raise SystemExit(f"--rows: unknown row(s) {unknown}; the {args.table} table has {[r[0] for r in rows]}")
        rows = tuple(r for r in rows if r[0] in wanted)
    if not pathlib.Path(args.motions).is_file():
        raise SystemExit(f"--motions: no such file {args.motions}")
    if args.table == "pulse":
        if not pathlib.Path(args.teacher).is_file():
            raise SystemExit(f"--teacher: no such file {args.teacher!r} (the pulse table distils it)")
        from train.policy import TEACHER_ENV_FIELDS, load_teacher, teacher_env_flags

        # the distilled rows take the teacher's physics and observation settings (goal form, ...;
        # their actions are their own, the teacher's labels relabelled); the from-scratch row gets
        # them as overrides, so all rows train in one env
        args.teacher_env_flags = teacher_env_flags(load_teacher(args.teacher).env_config, fields=TEACHER_ENV_FIELDS)
        # resolved once: a wrong --gen-clip is named now, not after the training
        args.gen_start, args.clip0_name = start_clip(args.motions, args.gen_clip), start_clip(args.motions, "0")[1]
    if args.samples < 1:
        raise SystemExit(f"--samples must be >= 1, got {args.samples}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    splits = [s for s in ("train", "test") if _has_split(args.motions, s)]

    def left() -> float:
        return args.time_limit - (time.monotonic() - t0) if args.time_limit else float("inf")

    stopped = None
    for name, trainer, own, progressive in rows:
        run_dir = out / name
        if checkpoint_samples(run_dir / "latest.pt") < args.samples:
            if left() <= 1.0:
                stopped = f"time limit before training row {name}"
                break
            argv = trainer_argv(args, trainer, own, progressive, run_dir, left() if args.time_limit else None)
            print(f"[ablations] {name}: {' '.join(argv)}", flush=True)
            train_row(trainer, argv)
            done = checkpoint_samples(run_dir / "latest.pt")
            if done < args.samples:
                stopped = f"row {name} stopped at {done} of {args.samples} samples"
                break
        stages = [(f"eval_{s}.json", lambda p, s=s: evaluate_row(args, run_dir / "latest.pt", s, p)) for s in splits]
        if args.table == "pulse":
            stages.append(("generate.json", lambda p: generate_row(args, run_dir / "latest.pt", p)))
        samples = checkpoint_samples(run_dir / "latest.pt")
        for filename, run_stage in stages:
            if stage_samples(run_dir / filename) == samples and not (
                    filename == "generate.json" and generate_settings_changed(args, run_dir / filename)):
                continue  # made from this checkpoint; one from fewer samples (or other settings) is made again
            if left() <= args.eval_reserve:
                stopped = f"time limit before {name}/{filename}"
                break
            print(f"[ablations] {name}: {filename}", flush=True)
            run_stage(run_dir / filename)
            stamp_samples(run_dir / filename, samples)
        if stopped:
            break

    from eval.imitation import write_json_atomic
    from warp_sim.io_atomic import atomic_write_text

    records = [row_record(out / name, name) for name, *_ in TABLES[args.table] if (out / name).is_dir()]
    table = format_table(args.table, records)
    atomic_write_text(out / "table.md", table)
    write_json_atomic(str(out / "table.json"), {"table": args.table, "samples": args.samples, "rows": records,
                                                "complete": stopped is None})
    print(table, end="")
    print(f"[ablations] {'stopped: ' + stopped + '; run the same command again to go on' if stopped else 'complete'}",
          file=sys.stderr)
    return records


if __name__ == "__main__":
    main()
