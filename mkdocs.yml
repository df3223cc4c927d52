site_name: usoctl
site_description: Control software of an autonomous robotic ultrasonic osteotomy cell
repo_url: https://github.com/usoctl/usoctl
strict: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - First simulated cut: tutorials/first-cut.md
      - "Slicer: plan, preview, register, check, cut, export": slicer.md
      - Curved osteotomies: tutorials/curved.md
      - A real LBR over FRI: tutorials/fri.md
      - Embedding in your own loop: embedding.md
      - Analysing tracked trials: tutorials/analyze.md
      - Calibrating the cell end to end: calibration.md
      - Calibration files and joint compliance: tutorials/calibration.md
      - The speed bench: tutorials/bench.md
      - "Safety evidence at scale: studies": study.md
  - Concepts:
      - The safety model: concepts/safety.md
      - The true blade: concepts/true-blade.md
      - Obstacle clearance: concepts/clearance.md
      - The control tick: concepts/tick.md
      - Architecture: concepts/architecture.md
  - Reference:
      - Command line: reference/cli.md
      - File formats: reference/formats.md
      - Constraint sets: reference/constraint-set.md
      - Python API: api.md
  - Benchmarks: benchmarks.md
  - Troubleshooting: troubleshooting.md
hooks:
  - mkdocs_hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - md_in_html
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
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3
validation:
  anchors: warn
