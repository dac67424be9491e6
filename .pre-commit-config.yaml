# pre-commit install  (then every commit runs these; `pre-commit run --all-files` runs them on the tree)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
  - repo: local
    hooks:
      - id: mypy
        name: mypy (attnops, posehead)
        entry: python -m mypy
        language: system
        types: [python]
        pass_filenames: false
