"""eval.bench_table: our records next to MuJoCo Warp's of the same scenario and worlds."""

import json

import pytest

from eval.bench_table import main, read_records, table, variant


def _lines(tmp_path):
    recs = [
        {"engine": "ours", "scenario": "ragdoll", "worlds": 4096, "world_steps_per_s": 3.0e6, "step_layout": "fused",
         "max_unroll": 16, "friction_tolerance_growth": 1.0, "block_dim": 64, "solves_per_step": 2.5,
         "contacts_mean": 57.0, "registers": 255, "local_bytes": 944, "device_bytes_per_world": 26012.0},
        {"engine": "ours", "scenario": "ragdoll", "worlds": 4096, "world_steps_per_s": 4.5e6, "step_layout": "compact",
         "max_unroll": 2, "spill_to_shared": None, "friction_tolerance_growth": 1.0, "block_dim": 64},
        {"engine": "ours", "scenario": "ragdoll", "worlds": 4096, "world_steps_per_s": 4.0e6, "step_layout": "fused",
         "max_unroll": 16, "spill_to_shared": 64, "block_dim": 64, "registers": 168, "local_bytes": 880},
        {"source": "d089bab", "engine": "ours", "scenario": "ragdoll", "worlds": 4096, "world_steps_per_s": 1.5e6,
         "step_layout": "fused", "max_unroll": 16},
        {"engine": "mujoco-warp", "scenario": "ragdoll", "worlds": 4096, "world_steps_per_s": 1.0e6,
         "device_bytes_per_world": 102400.0},
        {"engine": "ours", "scenario": "pd-stand", "worlds": 65536, "world_steps_per_s": 2.0e7, "step_layout": "fused"},
        {"engine": "mujoco-warp", "scenario": "pd-stand", "worlds": 65536, "error": "RuntimeError('out of memory')"},
    ]
    path = tmp_path / "layouts.jsonl"
    text = "Module kernels.step 1234 load on device 'cuda:0' took 3 ms  (cached)\n"
    text += "\n".join(json.dumps(r) for r in recs) + "\n"
    text += json.dumps(recs[0])[:40] + "\n"  # the last line of a call killed mid-write
    path.write_text(text)
    return path


def test_rows_ratios_and_variants(tmp_path, capsys):
    path = _lines(tmp_path)
    records = read_records([path])
    assert len(records) == 7  # the log line and the cut-off record are skipped
    assert "not a whole JSON record" in capsys.readouterr().err
    assert variant(records[0]) == ""
    assert variant(records[1]) == "max_unroll 2"
    assert variant(records[2]) == "spill_to_shared 64"
    assert variant(records[3]) == "source d089bab"
    rows = table(records).splitlines()
    by_variant = {r.split(" | ")[3]: r for r in rows[2:] if r.startswith("| ragdoll")}
    assert " 3.00x " in by_variant[""] and " 255 / 944 |" in by_variant[""] and " 2.50 " in by_variant[""]
    assert by_variant[""].endswith("| 25.4 (100.0) |")  # KB per world, ours (MuJoCo Warp's)
    assert all(r.count("|") == rows[0].count("|") for r in rows)
    assert " 4.50x " in by_variant["max_unroll 2"] and "compact" in by_variant["max_unroll 2"]
    assert " 1.50x " in by_variant["source d089bab"]
    assert " 4.00x " in by_variant["spill_to_shared 64"] and " 168 / 880 |" in by_variant["spill_to_shared 64"]
    stand = [r for r in rows if r.startswith("| pd-stand | 65,536 | fused")]
    assert len(stand) == 1 and "20,000,000" in stand[0] and "x |" not in stand[0]  # no reference, no ratio
    assert any("MuJoCo Warp failed: RuntimeError('out of memory')" in r for r in rows)


def test_cli_writes_the_table_and_names_an_empty_file(tmp_path):
    out = tmp_path / "table.md"
    assert main([str(_lines(tmp_path)), "--out", str(out)]) == 0
    assert out.read_text().startswith("| scenario | worlds | layout |")
    empty = tmp_path / "empty.jsonl"
    empty.write_text("no records here\n")
    with pytest.raises(SystemExit, match="empty.jsonl: no eval.bench records found"):
        main([str(empty)])


def test_two_runs_in_one_table_are_refused(tmp_path):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    rec = {"engine": "mujoco-warp", "scenario": "ragdoll", "worlds": 4096, "world_steps_per_s": 1.0e6}
    a.write_text(json.dumps(rec) + "\n")
    b.write_text(json.dumps(rec) + "\n")
    with pytest.raises(ValueError, match="b.jsonl: a second MuJoCo Warp record of ragdoll at 4096 worlds"):
        table(read_records([a, b]))
