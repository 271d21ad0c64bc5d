# The documentation site: `.venv/bin/pip install -e ".[docs]" && .venv/bin/mkdocs serve`.
# Built with `mkdocs build --strict` by tests/test_docs_site.py (a broken link, nav entry or
# docstring cross-reference fails the test run).  The tutorial notebooks are executed before they
# are rendered (tools/mkdocs_notebooks.py: nbclient, a time limit per cell), so their pages show
# their outputs; APMPC_DOCS_EXECUTE=false renders them as committed, for a quick serve.
site_name: apmpc
site_description: Aperiodic (event- and self-triggered) model predictive control for networked control systems
docs_dir: docs
strict: true

theme:
  name: material
  font: false            # the system's fonts: the site makes no request to a font service
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      accent: indigo
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      primary: indigo
      accent: indigo
      toggle:
        icon: material/brightness-4
        name: Light mode

extra_css:
  - stylesheets/extra.css

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

hooks:
  - tools/mkdocs_notebooks.py

plugins:
  - search
  - autorefs:
      resolve_closest: true
  - mkdocs-jupyter:
      include: ["tutorials/*.ipynb"]
      execute: false     # tools/mkdocs_notebooks.py has executed them
      allow_errors: false
      include_source: true
      ignore_h1_titles: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            docstring_options:
              ignore_init_summary: true
            extensions:
              - tools/griffe_sphinx_roles.py
            members_order: source
            filters: ["!^_"]
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            show_if_no_docstring: false
            heading_level: 2
            summary: true

nav:
  - Home: index.md
  - User guide:
      - The networked loop: guide/networked-loop.md
      - Strategies: guide/strategies.md
      - Which scheme should I use?: guide/which-scheme.md
      - Terminal ingredients: guide/terminal-ingredients.md
      - Results and certificates: guide/results-and-certificates.md
      - The network and its security: guide/network-and-security.md
      - Many loops on one channel: guide/many-loops.md
      - Setpoints and soft constraints: guide/setpoints-and-soft-constraints.md
      - Output feedback: guide/output-feedback.md
      - Figures for a paper: guide/figures.md
      - The plant node on a microcontroller: guide/microcontroller.md
      - Glossary: guide/glossary.md
      - Notes on the thesis: thesis-notes.md
  - Tutorials:
      - Your own linear plant: tutorials/own-linear-plant.ipynb
      - A nonlinear plant over a lossy network: tutorials/nonlinear-lossy-network.ipynb
  - Reference:
      - Scenario file: reference/scenario.md
      - Design and contracts: design.md
      - Reproduction of the thesis: reproduction.md
      - API reference:
          - api/index.md
          - apmpc: api/apmpc.md
          - apmpc.models: api/models.md
          - apmpc.strategies: api/strategies.md
          - apmpc.loop: api/loop.md
          - apmpc.ocp: api/ocp.md
          - apmpc.sets: api/sets.md
          - apmpc.numerics: api/numerics.md
          - apmpc.scenario: api/scenario.md
          - apmpc.study: api/study.md
          - apmpc.net: api/net.md
          - apmpc.plotting: api/plotting.md
