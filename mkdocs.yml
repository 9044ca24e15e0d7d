site_name: jaxcast
site_description: Ray casting in JAX, with jit, vmap and grad
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
  palette:
    scheme: default
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            extensions:
              - docs/.griffe_roles.py:SphinxRolesToCode
            docstring_style: google
            # Docstrings give types in the signature's annotations or the prose.
            docstring_options:
              warn_missing_types: false
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 3
validation:
  links:
    not_found: warn
    anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Accelerators: accelerators.md
      - Queries: queries.md
      - Gradients: gradients.md
      - Precision and robustness: precision.md
      - Threads, devices and sharding: parallelism.md
      - Compilation: compilation.md
  - Guides:
      - Scenes and normals: scenes.md
      - Cameras: cameras.md
      - LiDAR: lidar.md
      - Point queries: point-queries.md
      - Rendering and visibility gradients: rendering.md
      - What a render costs: render-cost.md
      - For trimesh users: trimesh.md
      - For Open3D users: open3d.md
      - Occupancy (contains): occupancy.md
      - Instances (moving scenes): instances.md
  - Examples: examples.md
  - Benchmarks:
      - Speed and the accuracy price list: benchmarks.md
      - Benchmark notes: benchmark-notes.md
  - How it works: internals.md
  - API reference: api.md
