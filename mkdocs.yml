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
markdown_extensions:
  - tables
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
      - The architecture and the data's way: architecture.md
  - DSO guide:
      - Grids and data: grids.md
  - Training and evaluation: results.md
  - Benchmarks: benchmarks.md
  - Reference:
      - Commands: reference/commands.md
      - Settings: reference/settings.md
      - Metrics: reference/metrics.md
      - REST API: reference/api.md
      - Key space and access control: reference/keys.md
      - Database: reference/database.md
