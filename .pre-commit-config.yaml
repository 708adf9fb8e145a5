# The checks that .ci/run runs before the tests, as local hooks: they use the tools installed by
# `pip install -e '.[test]'` (configured in pyproject.toml), so nothing is fetched and it works offline.
# Install once: `pre-commit install`; run all: `pre-commit run --all-files`.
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
        name: mypy (model, drivers, rig)
        entry: mypy
        language: system
        pass_filenames: false   # the files come from [tool.mypy] files
        types: [python]
      - id: lint-imports
        name: import-linter contracts
        entry: lint-imports
        language: system
        pass_filenames: false
        types: [python]
      - id: sizes
        name: module and function sizes (rig)
        entry: python .ci/sizes.py rig
        language: system
        pass_filenames: false
        types: [python]
      - id: sizes-drivers
        name: module and function sizes (drivers)
        entry: python .ci/sizes.py --max-function 80 drivers
        language: system
        pass_filenames: false
        types: [python]
      - id: reexports
        name: one import path per name
        entry: python .ci/reexports.py
        language: system
        pass_filenames: false
        types: [python]
