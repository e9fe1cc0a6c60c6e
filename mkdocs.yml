site_name: tvirl
site_description: Learning robot skills with Temporal Variational Inference, TorchRL-native
repo_name: tvirl
docs_dir: docs
site_dir: site
strict: true
validation:                # with strict, each of these fails the build
  omitted_files: warn      # a page under docs/ missing from nav
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn            # a link to a heading that does not exist
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Concepts: concepts.md
  - Data:
      - The data layer: data.md
      - Formats and converters: datasets.md
  - Recipes:
      - Every config group and override: recipes.md
      - Learning skills offline: tvi_offline.md
      - Hierarchical DDPG: hier_ddpg.md
      - Environments and experts: envs.md
      - Beyond one machine (torchrun, Ray): distributed.md
  - Method (in depth): method.md
  - Evaluation: evaluation.md
  - Results: results.md
  - Use TVILoss in your project: use_the_loss.md
  - API:
      - tvirl.data: api/data.md
      - tvirl.modules: api/modules.md
      - tvirl.objectives: api/objectives.md
      - tvirl.trainers and checkpoints: api/trainers.md
      - tvirl.eval: api/eval.md
      - tvirl.envs and tvirl.rl: api/envs_rl.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
            docstring_options:
              warn_unknown_params: false   # 'a, b: ...' entries document several parameters at once
              warn_missing_types: false    # types live in the signatures
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true   # an included file that moved fails the build
  - pymdownx.arithmatex:
      generic: true
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
