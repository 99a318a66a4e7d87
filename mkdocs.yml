site_name: coopcruise
site_description: Cooperative cruise control by distributed Nash-bargaining MPC, emulated on a Zenoh bus and recorded to MCAP
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [build/docs-tree]  # made by docs/hooks.py: the package as it installs
          options:
            docstring_style: google
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - The bargaining game: concepts/bargaining.md
      - Engines and clocks: concepts/engines.md
      - The network model: concepts/network.md
      - Design notes: design.md
  - How-to:
      - From Python: how-to/python.md
      - Sweeps: how-to/sweeps.md
      - Manoeuvres, networks, string stability: how-to/literature.md
      - Your own controller: how-to/your-controller.md
      - Containers: how-to/compose.md
      - Replay and counterfactuals: how-to/replay.md
      - Plots and tables: how-to/results.md
      - Foxglove: how-to/foxglove.md
      - Faults and bad traffic: how-to/faults.md
      - Trust on the bus: how-to/access-control.md
      - Several hosts: how-to/several-hosts.md
  - Reference:
      - Command line: reference/cli.md
      - Scenario fields: reference/scenario.md
      - Metrics: reference/metrics.md
      - The log: reference/log.md
      - Python API: reference/api.md
      - Environment variables: reference/environment.md
  - The five controllers compared: comparison.md
  - Benchmarks: benchmarks.md
