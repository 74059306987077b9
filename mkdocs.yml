site_name: cvptools
site_description: Differentiable multi-view geometry on PyTorch and Kornia, and CVP-MVSNet (cost volume pyramid MVS).
docs_dir: docs
strict: true
# The build hooks are not pages.
exclude_docs: |
  hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    primary: indigo

hooks:
  - docs/hooks/cli_reference.py

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # The package documents duck-typed arguments ("tensor or array") without hints,
              # and groups related arguments ("width, height: ..."): not errors.
              warn_missing_types: false
              warn_unknown_params: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Installation: install.md
  - File formats: formats.md
  - Concepts: concepts.md
  - Design notes: design.md
  - For kornia users: kornia.md
  - Real photographs: real_photos.md
  - COLMAP in and out: colmap.md
  - ONNX export: onnx.md
  - Adapt to your scenes: adapt.md
  - Tutorials:
      - tutorials/index.md
      - 1. Depth sampling vs resolution: tutorials/01_depth_sampling.md
      - 2. Residual search ranges: tutorials/02_residual_search_range.md
      - 3. CVP layers in your network: tutorials/03_layers_in_your_network.md
      - 4. Reconstruct a scene: tutorials/04_reconstruct_a_scene.md
  - CLI reference: cli.md
  - API reference:
      - cvptools.geometry: api/geometry.md
      - cvptools.layers: api/layers.md
      - cvptools.engine: api/engine.md
      - cvptools.models: api/models.md
      - cvptools.losses: api/losses.md
      - cvptools.data: api/data.md
      - cvptools.viz: api/viz.md
      - cvptools.training: api/training.md
      - cvptools.pipeline: api/pipeline.md
