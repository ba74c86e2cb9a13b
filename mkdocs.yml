site_name: brachyprep
site_description: Patient-specific, simulation-ready prostate brachytherapy models from DICOM-RT
repo_name: brachyprep
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
hooks:
  - benchmarks/docs_hook.py
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.superfences
exclude_docs: |
  stages.txt
nav:
  - Home: index.md
  - Status: status.md
  - Command line: cli.md
  - Cohort builds: cohort.md
  - Design: design.md
  - Scene configuration: scene.md
  - The sample patient: sample.md
  - Stages:
      - extract: stages/extract.md
      - cull: stages/cull.md
      - template: stages/template.md
      - tile: stages/tile.md
      - mesh, renumber, report: stages/mesh.md
      - kinv: stages/kinv.md
      - tag: stages/tag.md
  - The bundle: bundle.md
  - Runtime: runtime.md
  - Export: export.md
  - Interactive view: view.md
  - Benchmarks: benchmarks.md
  - Stability: stability.md
  - Results:
      - The sample: results/sample/index.md
      - The Eclipse phantom: results/eclipse/index.md
  - Changelog: changelog.md
