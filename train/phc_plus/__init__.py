"""Staged PHC+ training (python -m train.phc_plus): K primitives, then a composer.

    python -m train.phc_plus --config phc_plus.toml --out runs/phc      # or flags only (--help)
    python -m train.phc_plus --config phc_plus.toml --out runs/phc      # again: resumes where it stopped

Stages, each in its own subfolder of --out with the usual runner files (latest.pt, metrics.jsonl):
primitive_0 (all clips, progressive hard-negative mining), primitive_1 .. primitive_{K-2} (each on
its predecessor's hard set), primitive_{K-1} (fail-state recovery: fallen and far starts), composer
(weights over the frozen primitives, every clip). stages.json records the completed stages; the
composed policy is exported to phc_plus.safetensors (train.policy.load_teacher loads it).

Modules: config.py (PHCPlusConfig), stages.py (stages.json, shared stage plumbing),
primitive.py (a primitive stage), composer_stage.py (the composer stage), __main__.py (the CLI).
"""
