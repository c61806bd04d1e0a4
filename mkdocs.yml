# The documentation site: `make docs` builds it into site/ with warnings as errors
# (`mkdocs build --strict`). No page or plugin fetches anything from the internet.
site_name: torchrl_aops
site_description: Active Offline Policy Selection (A-OPS) for TorchRL
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  font: false            # no web fonts: the site works offline
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              # Returns sections are prose (continuation lines are not indented further),
              # and un-annotated arguments (array-likes) are described in the text.
              returns_multiple_items: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]

# Every page under docs/ must be listed here (tests/test_docs.py checks it): add topic pages
# (docs/mcap.md, docs/operators.md, docs/scale.md, docs/offline_zoo.md, ...) under "Guides".
nav:
  - Home: index.md
  - Design notes: design.md
  - Benchmarks: benchmarks.md
  - Guides:
      - Reading the report: report.md
      - Kernels: kernels.md
      - Sweeps and clusters: scale.md
      - Offline data and TorchRL datasets: datasets.md
      - MCAP logs and recordings: mcap.md
      - Logging to TensorBoard, CSV, W&B: logging.md
      - Operator in the loop: operators.md
      - Deciding what to deploy: deploy.md
      - Trust model: security.md
      - Reproducibility: reproducibility.md
      - Offline-trained zoo and OPE trust: offline_zoo.md
  - API reference:
      - Errors: api/errors.md
      - Selection: api/selection.md
      - Offline: api/offline.md
      - Workflow: api/workflow.md
      - Integrations: api/integrations.md
