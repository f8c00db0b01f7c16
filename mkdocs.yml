site_name: jaxfin
# The documentation site (mkdocs + mkdocs-material + mkdocstrings, the `docs` extra). The test suite
# builds it with `mkdocs build --strict` (tests/test_docs.py); `mkdocs serve` shows it locally.
site_description: Differentiable JAX simulator of a piezoelectric smart projectile fin under CGT model reference adaptive control
docs_dir: docs
strict: true
# Broken links and anchors fail the strict build.
validation:
  links:
    anchors: warn
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            docstring_style: null
            heading_level: 3
            show_signature_annotations: true
            separate_signature: true
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Using jaxfin:
      - Commands and outputs: commands.md
      - "Single runs: simulate, reproduce, compare": simulate.md
      - "Frequency domain: modal": frequency.md
      - Monte Carlo sweeps: sweep.md
      - Sensitivity: sensitivity.md
      - Worst case: worst-case.md
      - Tuning: tune.md
      - Co-design: codesign-study.md
      - Calibration: calibrate.md
      - Cluster runs: cluster.md
      - Gallery: gallery.md
  - Reference:
      - File formats: formats.md
      - Parameters: parameters.md
      - API: api.md
      - Reliability and exit codes: reliability.md
      - Co-design method: codesign.md
      - Calibration method: calibration.md
  - How it works:
      - The model: model.md
      - Solvers and accuracy: solvers.md
      - Gradients: gradients.md
      - Architecture: architecture.md
      - Validation: validation.md
