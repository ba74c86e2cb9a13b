# pre-commit install   (then ruff and mypy run on every commit; .ci/run runs the same checks)
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy (runtime and engine)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
