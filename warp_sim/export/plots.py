"""Training curves from the trainer's JSONL logs and per-clip error charts (matplotlib, Agg)."""

from __future__ import annotations

import json
import math
import numbers
import os
import warnings

from ..io_atomic import atomic_output

PNG_SUFFIXES = (".png",)
X_KEY = "samples"
NON_METRIC_KEYS = {"iter", "samples", "time_s"}  # axes, not curves


def _pyplot():
    import matplotlib
    matplotlib.use("Agg", force=True)  # headless: never touch a display
    import matplotlib.pyplot as plt
    return plt


def _is_number(v) -> bool:
    return (isinstance(v, numbers.Real) and not isinstance(v, bool)
            and math.isfinite(float(v)))


def read_jsonl_log(jsonl_path: str | os.PathLike) -> list[dict]:
    """The valid records of a training log; malformed lines are skipped with a warning naming the
    line. Raises ValueError when no line is valid."""
    jsonl_path = os.fspath(jsonl_path)
    if not os.path.isfile(jsonl_path):
        raise FileNotFoundError(f"{jsonl_path}: training log not found")
    records = []
    with open(jsonl_path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, start=1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as err:
                warnings.warn(f"{jsonl_path}:{lineno}: skipped malformed JSON line ({err.msg})")
                continue
            if not isinstance(rec, dict):
                warnings.warn(f"{jsonl_path}:{lineno}: skipped line, expected a JSON object")
                continue
            if not _is_number(rec.get(X_KEY)):
                warnings.warn(f"{jsonl_path}:{lineno}: skipped line without a numeric "
                              f"{X_KEY!r} field")
                continue
            rec["_line"] = lineno
            records.append(rec)
    if not records:
        raise ValueError(f"{jsonl_path}: no valid log line (each line must be a JSON object with "
                         f"a numeric {X_KEY!r} field)")
    return records


def plot_training_curves(jsonl_path: str | os.PathLike, out_png: str | os.PathLike,
                         keys: list[str] | None = None) -> list[str]:
    """Plot each numeric metric of a JSONL training log against ``samples``, one subplot per key.

    ``keys`` picks the metrics (default: every numeric key except iter/samples/time_s, in order
    of first appearance). Returns the keys plotted.
    """
    records = read_jsonl_log(jsonl_path)
    if keys is None:
        keys = []
        for rec in records:
            for k, v in rec.items():
                if k not in NON_METRIC_KEYS and not k.startswith("_") and k not in keys \
                        and _is_number(v):
                    keys.append(k)
    else:
        keys = list(keys)
        missing = [k for k in keys if not any(_is_number(r.get(k)) for r in records)]
        if missing:
            raise ValueError(f"{os.fspath(jsonl_path)}: no numeric values for key(s) "
                             f"{', '.join(missing)}")
    if not keys:
        raise ValueError(f"{os.fspath(jsonl_path)}: the log has no numeric metric to plot "
                         f"besides {', '.join(sorted(NON_METRIC_KEYS))}")

    plt = _pyplot()
    ncols = 1 if len(keys) == 1 else 2
    nrows = math.ceil(len(keys) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 2.8 * nrows), squeeze=False)
    try:
        for ax, key in zip(axes.ravel(), keys):
            pts = sorted((float(r[X_KEY]), float(r[key])) for r in records if _is_number(r.get(key)))
            xs, ys = zip(*pts)
            ax.plot(xs, ys, marker="." if len(xs) < 50 else None, linewidth=1.2)
            ax.set_title(key)
            ax.set_xlabel(X_KEY)
            ax.grid(True, alpha=0.3)
        for ax in axes.ravel()[len(keys):]:
            ax.set_visible(False)
        fig.suptitle(os.path.basename(os.fspath(jsonl_path)))
        fig.tight_layout()
        with atomic_output(out_png, PNG_SUFFIXES, "plot") as tmp_path:
            fig.savefig(tmp_path, dpi=100)
    finally:
        plt.close(fig)
    return keys


def _load_results(results, metric: str | None) -> tuple[list[dict], str, str]:
    source = "results"
    if isinstance(results, (str, os.PathLike)):
        source = os.fspath(results)
        if not os.path.isfile(source):
            raise FileNotFoundError(f"{source}: per-clip results file not found")
        with open(source, encoding="utf-8") as f:
            try:
                results = json.load(f)
            except json.JSONDecodeError as err:
                raise ValueError(f"{source}:{err.lineno}: not valid JSON ({err.msg})") from None
        if isinstance(results, dict):
            # eval.imitation's output ({"summary", "per_clip": [{"name", "success", "e_g_mpjpe", ...}]})
            # or {"clips": [...], ...} summaries
            for key in ("per_clip", "clips"):
                if isinstance(results.get(key), list):
                    results = results[key]
                    break
    if not isinstance(results, list) or not results:
        raise ValueError(f"{source}: expected a non-empty list of per-clip result objects")
    if metric is None:  # eval.imitation's global MPJPE, else the older name
        metric = "e_g_mpjpe" if isinstance(results[0], dict) and "e_g_mpjpe" in results[0] else "mpjpe_g_mm"
    rows = []
    for i, r in enumerate(results):
        if not isinstance(r, dict):
            raise ValueError(f"{source}: entry {i} is not an object")
        name_field = "clip" if "clip" in r else "name"
        for field in (name_field, "success", metric):
            if field not in r:
                raise ValueError(f"{source}: entry {i} has no field {field!r}"
                                 + (" (nor 'clip')" if field == "name" else ""))
        if not isinstance(r["success"], bool):
            raise ValueError(f"{source}: entry {i} field 'success' must be true/false")
        value = float("nan") if r[metric] is None else r[metric]  # None: a clip with no scored step
        if not (_is_number(value) or (isinstance(value, float) and math.isnan(value))):
            raise ValueError(f"{source}: entry {i} field {metric!r} must be a number, "
                             f"got {value!r}")
        rows.append({"clip": str(r[name_field]), "success": r["success"], "value": float(value)})
    return rows, source, metric


def plot_per_clip_errors(results, out_png: str | os.PathLike,
                         metric: str | None = None, max_clips: int = 80) -> int:
    """Horizontal bars of ``metric`` per clip, sorted by error (worst on top); failed clips are
    red and hatched. ``results``: list of ``{"clip" (or "name"), "success", metric}`` dicts or a
    JSON file of that, eval.imitation's output included; ``metric`` None: ``e_g_mpjpe`` where the
    entries have it, else ``mpjpe_g_mm``. With more than ``max_clips`` clips only the failed ones and then the worst successes
    are drawn (a chart of 10k bars is unreadable). Returns the number of clips plotted."""
    rows, _, metric = _load_results(results, metric)
    total, n_fail = len(rows), sum(not r["success"] for r in rows)

    def error_key(r):
        return (math.isnan(r["value"]), r["value"])

    if total > max_clips:
        failed = sorted((r for r in rows if not r["success"]), key=error_key)[-max_clips:]
        ok = sorted((r for r in rows if r["success"]), key=error_key)
        rows = failed + (ok[-(max_clips - len(failed)):] if len(failed) < max_clips else [])
    rows.sort(key=error_key)
    plt = _pyplot()
    height = max(2.5, 0.22 * len(rows) + 1.2)
    fig, ax = plt.subplots(figsize=(7.0, height))
    try:
        ys = range(len(rows))
        values = [0.0 if math.isnan(r["value"]) else r["value"] for r in rows]
        colors = ["tab:blue" if r["success"] else "tab:red" for r in rows]
        bars = ax.barh(list(ys), values, color=colors)
        for bar, r in zip(bars, rows):
            if not r["success"]:
                bar.set_hatch("//")
        ax.set_yticks(list(ys))
        ax.set_yticklabels([r["clip"] + ("" if r["success"] else "  (failed)") for r in rows],
                           fontsize=7 if len(rows) > 30 else 9)
        ax.set_xlabel(metric)
        shown = "" if len(rows) == total else f" (worst {len(rows)} shown)"
        ax.set_title(f"{metric} per clip: {total} clips, {n_fail} failed{shown}")
        ax.grid(True, axis="x", alpha=0.3)
        from matplotlib.patches import Patch
        ax.legend(handles=[Patch(color="tab:blue", label="success"),
                           Patch(facecolor="tab:red", hatch="//", label="failed")],
                  loc="lower right", fontsize=8)
        fig.tight_layout()
        with atomic_output(out_png, PNG_SUFFIXES, "plot") as tmp_path:
            fig.savefig(tmp_path, dpi=100)
    finally:
        plt.close(fig)
    return len(rows)
