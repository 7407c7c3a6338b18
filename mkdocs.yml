site_name: progvalve
site_description: >-
  Calibrate and tune programmable valves on a simulated electro-hydraulic boom with adaptive
  robust control.
site_dir: build/docs
strict: true
repo_name: progvalve
docs_dir: docs
exclude_docs: |
  griffe_prose.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - js/mathjax-config.js
  # MathJax loads in the reader's browser; the build itself fetches nothing.
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/griffe_prose.py:ProseToNotes
            docstring_style: numpy
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Command line: cli.md
  - The model:
      - The boom: model/boom.md
      - Flow maps: model/flowmaps.md
      - True valves: model/valves.md
      - Reference trajectory: model/trajectory.md
      - Working modes: model/modes.md
      - Controller: model/controller.md
      - Simulation: model/simulation.md
      - The rig profile: model/rig.md
      - Interpretations of the paper: model/interpretations.md
  - The service:
      - HTTP API: service/api.md
      - Settings: service/settings.md
      - Operations: service/operations.md
      - Security: service/security.md
      - Dashboard: service/dashboard.md
  - Digitising a datasheet chart: chart-digitising.md
  - Calibration: calibration.md
  - Tuning: tuning.md
  - Performance:
      - Performance: performance.md
      - Benchmark results: benchmarks.md
  - Examples: examples.md
  - API reference:
      - progvalve: reference/progvalve.md
      - Batches: reference/batch.md
      - Engine: reference/engine.md
      - Calibration and tuning: reference/calibration.md
      - Experiments: reference/experiments.md
      - REST client: reference/client.md
