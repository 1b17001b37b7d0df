# The docs site: `mkdocs build --strict` (tests/test_docs.py builds it, warnings as errors).
site_name: homog
docs_dir: docs
strict: true
markdown_extensions:
  - attr_list
  - tables
  - toc:
      permalink: false
nav:
  - Home: index.md
  - The command line: cli.md
  - Python API: api.md
  - The estimator: estimator.md
  - Verdict and bound: verdict-and-bound.md
  - Architecture: architecture.md
  - Benchmarks: benchmarks.md
  - Reliability: reliability.md
  - Decisions:
      - decisions/README.md
      - decisions/001-msac-default.md
      - decisions/002-tracking-at-full-resolution.md
      - decisions/003-refinements-and-evidence.md
      - decisions/004-block-compositing.md
      - decisions/005-reweighting.md
      - decisions/006-overlap-evidence.md
      - decisions/007-sprt-model-cost.md
      - decisions/008-adjustment-loss.md
      - decisions/009-stacks.md
      - decisions/010-tracks-weighted-where-located.md
      - decisions/011-tracks-at-one-resolution.md
      - decisions/012-tracks-before-escalating.md
  - Changelog: CHANGELOG.md
validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
