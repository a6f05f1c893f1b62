# The documentation site: `pip install ".[docs]"`, then `mkdocs serve` (or `mkdocs build --strict`, as .ci/run does).
# The API pages are written by mkdocstrings from the docstrings, by static analysis: nothing is imported, so no torch.
site_name: Sparse4D-edge
site_description: Sparse4Dv3 camera 3D detection and tracking on ONNX Runtime, torch-free
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts and architecture: architecture.md
  - The model: model.md
  - Exporting models: export.md
  - The runtime API: runtime.md
  - Datasets and metrics: datasets.md
  - Training:
      - Training: training.md
      - The over-fit check: training-overfit.md
      - Data parallel and clusters: training-distributed.md
      - Where an iteration's time goes: training-profile.md
  - Backends and precision: precision.md
  - Fleet runs: fleet.md
  - Recordings (ROS bags, live input): recordings.md
  - On the robot (the ROS 2 node): ros2.md
  - Running on ARM: arm.md
  - Viewers (Foxglove, rerun): viewers.md
  - The run report: report.md
  - Performance: performance.md
  - Reliability: reliability.md
  - API reference:
      - runtime: api/runtime.md
      - Boxes, datasets, files: api/data.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets: # --8<-- "FILE" includes a file of the repository (the rig schema), so it has one home
      base_path: ["."]
      check_paths: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            allow_inspection: false # static analysis only: torch and onnxruntime are never imported
            docstring_style: google # Args:/Returns:/Raises: sections where a docstring has them, prose elsewhere
            show_source: false
            members_order: source
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            heading_level: 2
