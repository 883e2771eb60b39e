site_name: stewart_jax
site_description: Differentiable JAX engine for the kinematic calibration of Stewart platforms (Zhuang & Roth 1993)
repo_url: https://github.com/stewart-jax/stewart_jax
edit_uri: ""
copyright: MIT License, © 2026 stewart_jax developers
strict: true
exclude_docs: |
  hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_object_full_path: false
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            show_if_no_docstring: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - The paper's method: guides/paper-method.md
      - "Real campaigns: tracker points, frames, units, scale, outliers": guides/real-campaigns.md
      - "Partial measurements: one target, distances": guides/partial-measurements.md
      - Configuration design: guides/design.md
      - Monte Carlo studies and multi-process runs: guides/studies.md
      - Reports: guides/reports.md
      - From calibration to the controller: guides/controller.md
  - Notebooks: notebooks.md
  - File formats: file-formats.md
  - CLI reference: cli.md
  - API reference:
      - Overview: api/index.md
      - Numerics: api/numerics.md
      - Model: api/model.md
      - Campaign: api/campaign.md
      - Calibration: api/calibration.md
      - Planning: api/planning.md
      - Reports: api/reports.md
  - Benchmarks: benchmarks.md
  - Decisions: decisions.md
  - Changelog: changelog.md
