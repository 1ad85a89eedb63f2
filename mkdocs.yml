site_name: skylanes
site_description: Collision-free drone trajectory planning for UAS Traffic Management on a space-time graph
docs_dir: docs
site_dir: site
strict: true
nav:
  - Home: index.md
  - The model: model.md
  - Flight graph: graph.md
  - Zones: zones.md
  - Airspace and planning: planning.md
  - The fast planner: fast-planner.md
  - In-flight replanning: inflight.md
  - Kernels, stepped through: kernels.md
  - Simulation: simulation.md
  - The airspace viewer: viewer.md
  - Delivery: delivery.md
  - Experiments: experiments.md
  - Reproduction: reproduction.md
  - The USS service: service.md
  - Running several servers: deploy.md
  - ASTM F3548 intents: f3548.md
  - Performance: performance.md
  - Development: development.md
  - API reference:
      - api/graph.md
      - api/zones.md
      - api/intents.md
      - api/airspace.md
      - api/planners.md
      - api/inflight.md
      - api/requests.md
      - api/plans.md
      - api/trajectory.md
      - api/verify.md
      - api/schedule.md
      - api/delivery.md
      - api/sim.md
      - api/viz.md
      - api/experiments.md
      - api/service.md
      - api/errors.md
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_signature: true
            show_signature_annotations: true
            separate_signature: true
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
