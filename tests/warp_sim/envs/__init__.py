"""Environment tests. A package so that this folder's test_imitation.py does not clash with
tests/eval/test_imitation.py under pytest's default (prepend) import mode."""
