# The documentation site: `make docs` builds it strictly (every warning is an error) into site/.
site_name: sgac-vla
site_description: Self-guidance and adaptive chunking for generative robot policies, at inference time.
docs_dir: docs
site_dir: site
strict: true
use_directory_urls: false
exclude_docs: |
  history/
  _ext/
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: material
  font: false   # system fonts: the site loads nothing from outside itself (no Google Fonts request)
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # the docstrings' reStructuredText tables, literal blocks and roles, as Markdown
            extensions: [docs/_ext/rst_markdown.py:RstToMarkdown]
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
      # GitHub's anchors, so that a link such as eval_libero.md#vla-checkpoints-lerobot-π0--π05--smolvla-openvla-oft
      # works on the site and on the forge alike
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
nav:
  - Getting started: index.md
  - Self-guidance:
      - self_guidance.md
      - LeRobot policies (velocity, ε): diffusion_guidance.md
      - Transformer VLAs (activation steering): activation_steering.md
  - Executors:
      - executors.md
      - Adaptive rules, measured: adaptive_rules.md
  - Evaluation:
      - evaluation.md
      - Moving-target LIBERO-Spatial and sgac-eval: eval_libero.md
      - Ray backend: ray_backend.md
      - The built-in policy: default_policy.md
      - The Push-T policy: pusht_policy.md
      - Push-T Table 1, measured: pusht_table1.md
      - The camera policy: camera_policy.md
  - Deployment:
      - deploy_so100.md
      - Security model: security.md
  - Results: RESULTS.md
  - Reproducing a study: reproducing.md
  - API reference:
      - api/index.md
      - sgac_vla.guidance: api/guidance.md
      - sgac_vla.executors: api/executors.md
      - sgac_vla.execution: api/execution.md
      - sgac_vla.diffusion: api/diffusion.md
      - sgac_vla.hooks: api/hooks.md
      - sgac_vla.deploy: api/deploy.md
      - eval_libero.methods: api/methods.md
  - Changelog: changelog.md
