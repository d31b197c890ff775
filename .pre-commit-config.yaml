# The checks .ci/run makes before the tests, on every commit: `pip install -e '.[dev]' && pre-commit install`.
# Local hooks run the tools of the project's own environment (nothing is downloaded).
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (project config)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
