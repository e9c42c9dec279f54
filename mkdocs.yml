# The docs site (`make docs`: the reference pages generated from the code, then `mkdocs build --strict` into
# site/). Offline by construction: no web fonts (font: false), every asset and the search index served by the
# site itself. Not Material's offline plugin: from file:// it loads a search shim from unpkg.com.
site_name: V2G PI-TD3
site_description: Voltage-aware V2G charging for a CPO, steered by a physics-informed TD3 agent
docs_dir: docs
site_dir: site
use_directory_urls: false
strict: true
theme:
  name: material
  font: false
  features:
    - navigation.sections
    - search.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            show_source: false
            docstring_style: google
            heading_level: 3
markdown_extensions:
  - tables
  - pymdownx.snippets:  # deploy/README.md into the operator guide, one text in two places
      base_path: ["."]
      check_paths: true
  - admonition
  - toc:
      permalink: true
validation:
  links:
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts:
      - The repository's layout: layout.md
      - The architecture and the data's way: architecture.md
      - The charging world: charging-world.md
      - "The brain's shield": shield.md
  - Operator guide:
      - The service stack: stack.md
      - Many sites, many feeders: many-sites.md
      - The system of record: records.md
      - "The operator's view": operator-view.md
      - Compose: compose.md
  - DSO guide:
      - "A DSO's own grid": dso-grid.md
      - Grids and data: grids.md
      - "OpenADR 3: limits, not the network": openadr.md
  - Charge points: ocpp.md
  - Security: security.md
  - Training and evaluation:
      - Training PI-TD3 and TD3: training.md
      - Results: results.md
      - Library API: library.md
      - Library API reference: library-api.md
  - Benchmarks:
      - Measured: measured.md
      - The benchmarks: benchmarks.md
  - Reference:
      - Commands: reference/commands.md
      - Settings: reference/settings.md
      - Metrics: reference/metrics.md
      - REST API: reference/api.md
      - Key space and access control: reference/keys.md
      - Database: reference/database.md
