"""A Markdown table of `eval.bench` records, ours next to MuJoCo Warp from the same run.

    python -m eval.bench_table layouts.jsonl [more.jsonl ...] [--out table.md]

Reads JSON lines (the records `eval.bench` prints, one per line, as `eval/gpu_session.sh bench`
keeps them in layouts.jsonl; other lines are skipped) or a bench `--out` summary. Each of our
records gets a row: scenario, worlds, step layout and what else sets it apart from the default
(source tree, loop-unroll limit, friction-tolerance growth, block size), world-steps/s and its
ratio to MuJoCo Warp's record of the same scenario and worlds. Ratios are only meaningful
between records of one run on one card: give it one run's records (a second MuJoCo Warp record
of a scenario and batch size is refused).
"""

import argparse
import json
import pathlib
import sys

DEFAULTS = {"source": None, "max_unroll": 16, "spill_to_shared": None, "friction_tolerance_growth": 1.0,
            "block_dim": 64, "tile_lanes": 8}


def read_records(paths) -> list[dict]:
    """The bench records of every file, each tagged with its file (``_file``)."""
    records = []
    for path in paths:
        text = pathlib.Path(path).read_text()
        try:  # a bench --out summary
            whole = json.loads(text)
            if isinstance(whole, dict) and "results" in whole:
                records += [{**r, "_file": str(path)} for r in whole["results"]]
                continue
        except json.JSONDecodeError:
            pass
        for line_no, line in enumerate(text.splitlines(), 1):
            line = line.strip()
            if not line.startswith("{"):
                continue  # log lines of the bench (module loads, warnings)
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:  # a line cut off by a killed call
                print(f"{path}:{line_no}: skipped, not a whole JSON record ({e.msg})", file=sys.stderr)
                continue
            if isinstance(rec, dict) and "engine" in rec:
                records.append({**rec, "_file": str(path)})
    return records


def variant(rec: dict) -> str:
    """What sets the record apart from the default build and settings ("" for none)."""
    parts = []
    for key, default in DEFAULTS.items():
        value = rec.get(key, default)
        if value is not None and value != default:  # None: the setting does not apply (tile_lanes)
            parts.append(f"{key} {value}")
    return ", ".join(parts)


def _num(x, fmt="{:,.0f}"):
    return fmt.format(x) if isinstance(x, (int, float)) else ""


def table(records: list[dict]) -> str:
    reference, where = {}, {}  # (scenario, worlds) -> MuJoCo Warp's world-steps/s, its file
    reference_bytes = {}  # (scenario, worlds) -> MuJoCo Warp's device bytes per world
    for rec in records:
        if rec.get("engine") == "mujoco-warp" and "world_steps_per_s" in rec:
            key = (rec["scenario"], rec["worlds"])
            if key in reference:
                raise ValueError(f"{rec.get('_file')}: a second MuJoCo Warp record of {key[0]} at {key[1]} worlds "
                                 f"(the first in {where[key]}): one run per table")
            reference[key], where[key] = rec["world_steps_per_s"], rec.get("_file")
            reference_bytes[key] = rec.get("device_bytes_per_world")
    rows = ["| scenario | worlds | layout | variant | world-steps/s | MuJoCo Warp | ours / MJW | solves per "
            "step | contacts | registers / local B | KB per world (MJW) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    ours = [r for r in records if r.get("engine") == "ours" and "scenario" in r]
    ours.sort(key=lambda r: (r["scenario"], r.get("worlds", 0), variant(r), r.get("step_layout", "")))
    for rec in ours:
        key = (rec["scenario"], rec.get("worlds"))
        ref = reference.get(key)
        speed = rec.get("world_steps_per_s")
        ratio = f"{speed / ref:.2f}x" if ref and isinstance(speed, (int, float)) else ""
        regs = (f"{rec['registers']} / {rec['local_bytes']}" if "registers" in rec and "local_bytes" in rec
                else "")
        kb, ref_bytes = "", reference_bytes.get(key)
        if isinstance(rec.get("device_bytes_per_world"), (int, float)):
            kb = f"{rec['device_bytes_per_world'] / 1024:.1f}"
            if isinstance(ref_bytes, (int, float)):
                kb += f" ({ref_bytes / 1024:.1f})"
        rows.append(f"| {rec['scenario']} | {_num(rec.get('worlds'))} | {rec.get('step_layout', '')} | "
                    f"{variant(rec)} | {_num(speed) if 'error' not in rec else 'error'} | {_num(ref)} | {ratio} | "
                    f"{_num(rec.get('solves_per_step'), '{:.2f}')} | {_num(rec.get('contacts_mean'), '{:.1f}')} | "
                    f"{regs} | {kb} |")
    for rec in records:
        if rec.get("engine") == "mujoco-warp" and "error" in rec:
            rows.append(f"| {rec['scenario']} | {_num(rec.get('worlds'))} | MuJoCo Warp failed: "
                        f"{rec['error'][:120]} | | | | | | | | |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="+", help="JSON-lines files of eval.bench records, or bench --out summaries")
    p.add_argument("--out", help="write the table here as well")
    args = p.parse_args(argv)
    records = read_records(args.paths)
    if not records:
        raise SystemExit(f"{', '.join(args.paths)}: no eval.bench records found")
    try:
        text = table(records)
    except ValueError as e:  # records of two runs
        raise SystemExit(str(e)) from None
    print(text, end="")
    if args.out:
        from warp_sim.io_atomic import atomic_write_text

        atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
