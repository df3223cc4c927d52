site_name: usoctl
site_description: Control software of an autonomous robotic ultrasonic osteotomy cell
repo_url: https://github.com/usoctl/usoctl
strict: true
nav:
  - Home: index.md
  - Embedding: embedding.md
  - Safety studies: study.md
  - API reference: api.md
hooks:
  - mkdocs_hooks.py
theme:
  name: mkdocs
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
