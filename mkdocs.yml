site_name: aicbf-torch
site_description: NN adaptive observers and adaptive interplay control barrier functions (AI-CBF) in PyTorch
docs_dir: docs
strict: true
theme:
  name: mkdocs
nav:
  - Home: index.md
  - The method: method.md
  - Paper to code: paper-mapping.md
  - Reproduction: reproduction.md
  - Sweeps: sweeps.md
  - Safety filter (gymnasium): safety-filter.md
  - Extending: extending.md
  - Performance: performance.md
  - Reliability: reliability.md
  - API reference:
      - Observers: api/observers.md
      - Learning laws: api/laws.md
      - Barriers: api/barriers.md
      - Control: api/control.md
      - Dynamics: api/dynamics.md
      - Simulation: api/sim.md
      - Sensing and estimators: api/sensing.md
      - Scenarios: api/scenarios.md
      - Logging: api/logging.md
      - Checkpoints: api/checkpoints.md
      - Monte Carlo: api/montecarlo.md
      - Sweeps: api/sweeps.md
      - Environments: api/envs.md
not_in_nav: |
  claims.json
  javascripts/mathjax/README.md
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - scripts/griffe_rst_roles.py:RstRoles
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            merge_init_into_class: true
            show_signature_annotations: false
            filters: ["!^_"]
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/mathjax/tex-svg.js
