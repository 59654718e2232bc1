# The checks of `make lint`, before each commit: `pip install pre-commit && pre-commit install`.
# They run the ruff that `make install` put in .venv, with the same arguments, so the hook and
# `make lint` can never disagree.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/python -m ruff check src tests experiments
        language: system
        pass_filenames: false
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/python -m ruff format --check src tests experiments
        language: system
        pass_filenames: false
        types: [python]
