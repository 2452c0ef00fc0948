site_name: torchprobe
site_description: Batched motion planning under multimodal predictions with active probing, in PyTorch
docs_dir: docs
strict: true
theme:
  name: readthedocs
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Design: design.md
  - Shapes and functions: shapes.md
  - Planners: planners.md
  - Predictors: predictors.md
  - Scenarios: scenarios.md
  - Evaluation: evaluation.md
  - Performance: performance.md
  - Reliability: reliability.md
  - Any highway-env environment: control.md
  - Layout: layout.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            show_submodules: false
