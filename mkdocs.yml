site_name: torchikkt
site_description: Inverse KKT motion optimization in PyTorch — learn trajectory costs from demonstrations, then plan with them.
repo_name: torchikkt
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  *.py

theme:
  name: material
  font: false  # the system's fonts: the site loads nothing from the network (no Google Fonts)
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:  # the formulas become MathML when the site is built (docs/hooks.py)
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Inverse KKT: concepts/inverse-kkt.md
      - Weight maps: concepts/weight-maps.md
      - Multipliers and the KKT loss: concepts/multipliers.md
      - The exact fit: concepts/exact-fit.md
      - Noisy demos: concepts/noisy-demos.md
      - The planner: concepts/planner.md
  - Guides:
      - Fit a cost: guides/fit.md
      - Plan with it: guides/plan.md
      - The KKT loss in your training loop: guides/kkt-loss.md
      - Your own robot: guides/robot.md
      - See what was learned (viewer): guides/viewer.md
      - Learning dynamics and constraint parameters: guides/dynamics.md
      - Lightning: guides/lightning.md
      - LeRobot datasets: guides/lerobot.md
      - Reliability: guides/reliability.md
      - The command line in practice: guides/cli.md
  - Reference:
      - Command line: reference/cli.md
      - Recipes: reference/recipes.md
      - report.json: reference/report.md
      - Errors and exit codes: reference/errors.md
      - Data formats: reference/data-formats.md
  - Experiments:
      - experiments/index.md
      - point2d: experiments/point2d.md
      - time-profile: experiments/time-profile.md
      - noise: experiments/noise.md
      - box-slide: experiments/box-slide.md
      - door: experiments/door.md
      - drawer: experiments/drawer.md
      - pdp-arm: experiments/pdp-arm.md
      - LASA: experiments/lasa.md
      - transfer: experiments/transfer.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - Dependencies: dependencies.md
  - API reference:
      - api/index.md
      - torchikkt: api/torchikkt.md
      - torchikkt.problem: api/problem.md
      - torchikkt.costs: api/costs.md
      - torchikkt.kkt: api/kkt.md
      - torchikkt.plan: api/plan.md
      - torchikkt.robot: api/robot.md
      - torchikkt.tasks: api/tasks.md
      - torchikkt.data: api/data.md
      - torchikkt.baselines: api/baselines.md
      - torchikkt.train: api/train.md
      - torchikkt.viz: api/viz.md
      - config, report, errors: api/config.md
  - Changelog: changelog.md
