site_name: bpe-mav
site_description: Bearing-only formation control of drone swarms over MAVLink
docs_dir: docs
strict: true
theme:
  name: readthedocs
nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - Scenario files: scenarios.md
  - Commands: commands.md
  - Python API: api.md
  - Autopilots: autopilots.md
  - Ground stations and SDKs: clients.md
  - Watching in Foxglove: live.md
  - Studies: studies.md
  - Design: design.md
  - Benchmarks: benchmarks.md
  - Testing: testing.md
  - Troubleshooting: troubleshooting.md
exclude_docs: |
  figures/
hooks:
  - tools/mkdocs_hooks.py
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            heading_level: 2
            members_order: source
            show_signature_annotations: true
