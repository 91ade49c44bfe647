site_name: sosmc
site_description: 6-DOF AUV simulation, sliding mode control (SMC) and energy sub-optimal SMC (SOSMC)
docs_dir: docs
theme:
  name: readthedocs
strict: true
exclude_docs: |
  gen_cli.py
nav:
  - Home: index.md
  - The vehicle model: model.md
  - Controllers: control.md
  - Plant uncertainty: uncertainty.md
  - Thrusters, current and sensors: realism.md
  - Scenarios and files: scenarios.md
  - Numerics: numerics.md
  - Metrics: metrics.md
  - Modelling decisions: decisions.md
  - Studies beyond the paper: studies.md
  - Output files: outputs.md
  - Command line: cli.md
  - Python API: api.md
hooks:
  - docs/gen_cli.py
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - def_list
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
extra_javascript:
  - js/mathjax-config.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
