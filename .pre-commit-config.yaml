# The same checks as `make lint`, before each commit: `.venv/bin/pre-commit install` once (make test installs the
# tool with the dev extra). Local hooks run the project's own pinned tools from .venv, so a hook and CI never
# disagree about a version.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (the packages of pyproject.toml)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
      - id: import-contracts
        name: import contracts (.importlinter)
        entry: .venv/bin/lint-imports
        language: system
        pass_filenames: false
        types: [python]
