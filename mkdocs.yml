# The documentation site: `nox -s docs` (or `mkdocs build --strict`, `mkdocs serve`), checked by
# tests/test_docs_site.py, which also runs every ```bash and ```python block of these pages.
site_name: jaxquad
site_description: JAX-vectorised Monte Carlo robustness studies for quadrotor attitude control
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# Every link, page and anchor must resolve (`--strict` turns these warnings into errors).
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Overview: index.md
  - Getting started: getting-started.md
  - User guide:
      - Single closed loops: simulate.md
      - Sweeps: sweeps.md
      - A notebook session: notebook.md
      - Statistics: statistics.md
      - Reports: reports.md
      - Gain tuning: tuning.md
      - Worst-case search: worst-case.md
      - Your own controller: controllers.md
      - Your airframe: airframe.md
      - How rare is failure: failure.md
  - Inside jaxquad:
      - The model and its Python API: model.md
      - The QP solver: qp.md
      - Layout: layout.md
      - Interpretation defaults: paper-notes.md
      - Verification: verification.md
      - Performance: performance.md
  - API reference:
      - jaxquad.params: api/params.md
      - jaxquad.dynamics: api/dynamics.md
      - jaxquad.fuzzy: api/fuzzy.md
      - jaxquad.observer: api/observer.md
      - jaxquad.qp: api/qp.md
      - jaxquad.controllers: api/controllers.md
      - jaxquad.simulate: api/simulate.md
      - jaxquad.metrics: api/metrics.md
      - jaxquad.study: api/study.md
      - jaxquad.sweep: api/sweep.md
      - jaxquad.errors: api/errors.md
      - jaxquad.analysis.stats: api/stats.md
      - jaxquad.report: api/report.md
      - jaxquad.search: api/search.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # The docstrings are Google style with types in the signatures, and name parameters that
            # share a description together ("samples, seed: ..."), which griffe would flag.
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true
