# pendulab's documentation site: the docs/ pages, README.md as the home page, and an API
# reference rendered by mkdocstrings from the numpydoc docstrings (docs/api, written by
# tools/gen_api.py). Build: `pip install -e ".[docs]" && mkdocs build --strict`; CI
# builds it in strict mode (.ci/run), so a broken link, anchor or reference fails.
site_name: pendulab
site_description: Reinforcement-learning controllers for the Quanser IP02 inverted pendulum on a cart
docs_dir: docs
site_dir: site
use_directory_urls: false
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - toc.follow
    - search.highlight
    - content.code.copy

hooks:
  - tools/site_hooks.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - toc:
      permalink: true
      # GitHub's anchors (the pages link to each other as a repository browser shows them)
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - tables
  - admonition
  - attr_list
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: false
            separate_signature: true
            merge_init_into_class: true
            show_if_no_docstring: true

nav:
  - Home: index.md
  - Getting started:
      - Models: models.md
      - Training: training.md
      - The paper's study: reproduce.md
      - Notebooks: notebooks/index.md
      - Policy files: policy-format.md
  - Analyses:
      - Sensitivity: sensitivity.md
      - Region of attraction: roa.md
      - Robustness: robustness.md
      - Comparison of recipes: compare.md
      - PPO: ppo.md
  - The lab and the rig:
      - Virtual lab: virtual-lab.md
      - Identification: sysid.md
      - Rig: rig.md
      - Live view: telemetry.md
      - Commissioning: commission.md
      - Constraints (MPC, safety filter): mpc.md
      - Swing-up: swingup.md
      - Export: export.md
      - Log format: log-format.md
  - Engineering:
      - Architecture: architecture.md
      - Reliability: reliability.md
      - Scale-out: scale-out.md
      - Benchmarks: benchmarks.md
  - API reference:
      - Core: api/core.md
      - Constraints: api/constraints.md
      - Environments: api/envs.md
      - Training: api/train.md
      - Cross-evaluation: api/evaluate.md
      - Sensitivity: api/sensitivity.md
      - Region of attraction: api/roa.md
      - Virtual lab: api/virtual_lab.md
      - Robustness: api/robustness.md
      - Comparison: api/compare.md
      - Identification: api/sysid.md
      - Rig: api/rig.md
      - Commissioning: api/commission.md
      - Swing-up: api/swingup.md
      - Export: api/export.md
      - The study: api/study.md
      - Command line: api/cli.md
