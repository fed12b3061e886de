site_name: granular_jax
site_description: Start/stop angles of repose of granular chute flows, mu(I) continuum (diffrax) and 2D frictional DEM (jax-md), joined by differentiable calibration
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.highlight

# the hook generates the API reference, the study pages and the notebook pages (see docs/hooks.py)
hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
  griffe_rst.py
  __pycache__/

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.details

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      include_source: true
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/griffe_rst.py:RstRoles   # reST roles in docstrings -> code spans
            docstring_style: null
            show_source: false
            show_root_heading: false
            show_root_toc_entry: false
            members_order: source
            show_submodules: false
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Models:
      - Continuum: continuum.md
      - DEM: dem.md
      - Nonlocal rheology: nonlocal.md
      - Open chute: open-chute.md
      - LAMMPS engine: lammps.md
  - Fitting:
      - Calibration: calibration.md
      - De-biasing lab angles: debias.md
      - Lab runs of the open chute: erosion-fit.md
  - Scaling over devices and hosts: scaling.md
  - Benchmarks: benchmarks.md
  - Notebooks: []
  - Studies: []
  - API reference: []
