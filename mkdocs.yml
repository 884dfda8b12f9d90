site_name: advgym
site_description: Find and measure the rare catastrophic failures of reinforcement-learning agents (Gymnasium + Stable-Baselines3)
docs_dir: docs
strict: true

theme:
  name: material
  font: false  # the system's fonts: no request to Google Fonts, and the site reads the same offline
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight

# The plots of the benchmark results live beside their tables in benchmarks/results/; docs/results/plots
# is a link to that folder, and only its images are part of the site (the tables are included as snippets).
exclude_docs: |
  /hooks.py
  /griffe_docstrings.py
  /results/plots/*
  !/results/plots/*.png
  /guide/example-report/*
  !/guide/example-report/report.md
  !/guide/example-report/report.html
  !/guide/example-report/*.png
  !/guide/example-report/videos/

hooks:
  - docs/hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  # Search runs in a web worker, which browsers refuse to pages opened from disk (file://): the site's search
  # works served (mkdocs serve, python -m http.server), the pages read the same either way (docs/getting-started.md).
  # Material's offline plugin would fetch a worker shim from unpkg.com at view time instead: not offline either.
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/griffe_docstrings.py:DocstringStyle
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - guide/index.md
      - Evaluate your own agent: guide/own-agent.md
      - A policy trained elsewhere: guide/elsewhere.md
      - Stock envs and your own: guide/stock-envs.md
      - Your own env: guide/your-own-env.md
      - Read the report: guide/report.md
      - An example report: guide/example-report/report.md
      - Choose an estimator: guide/estimators.md
      - "Peer methods: cross-entropy and splitting": guide/peers.md
      - Harden an agent: guide/hardening.md
      - "The domain contract": guide/domain.md
      - Run on Ray: guide/ray.md
  - Command line: cli.md
  - Domains and agents: domains.md
  - The statistics: statistics.md
  - Results:
      - results/index.md
      - How they are made: results/method.md
      - Failure search: results/search.md
      - Risk estimation: results/estimation.md
      - "The AVF: MLP or DND": results/avf.md
      - Coverage of the intervals: results/coverage.md
      - Anytime-valid runs: results/anytime.md
      - "Certifying p < p0: the hedged run": results/certification.md
      - Rollout throughput: results/throughput.md
      - Rare failures: results/rare-failures.md
      - "Peer methods: cross-entropy and splitting": results/peers.md
  - Faults it survives: faults.md
  - Results on another machine: reproducibility.md
  - Security: security.md
  - Contributing: contributing.md
  - API reference:
      - api/index.md
      - advgym.wrappers: api/wrappers.md
      - advgym.common: api/common.md
      - advgym.engine: api/engine.md
      - advgym.data: api/data.md
      - advgym.avf: api/avf.md
      - advgym.search: api/search.md
      - advgym.estimation: api/estimation.md
      - advgym.hardening: api/hardening.md
      - advgym.evaluation: api/evaluation.md
      - advgym.report: api/report.md
      - advgym.cli: api/cli.md
