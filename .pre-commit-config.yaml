# What `make test` lints, before every commit: ruff check, ruff format, mypy --strict, hadolint.
# The hooks run the project's own tools from .venv (the versions `make test` uses), so set up
# once with:  make .venv/.installed-test && .venv/bin/pip install pre-commit && .venv/bin/pre-commit install
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy --strict (whole tree, as make test)
        entry: .venv/bin/mypy --strict .
        language: system
        types_or: [python, pyi, toml]
        pass_filenames: false
      - id: hadolint
        name: hadolint Dockerfile
        entry: .venv/bin/hadolint
        language: system
        files: ^Dockerfile$
