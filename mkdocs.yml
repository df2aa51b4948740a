site_name: av-clpf
site_description: MB-CLPF (model-based constraint learning from proactive feedback) on box-pushing grids and SUMO road networks
docs_dir: docs
site_dir: site
theme:
  name: readthedocs
nav:
  - Overview: index.md
  - Design choices: design.md
  - Learning: learning.md
  - Deployment: deployment.md
  - Where a cell's time goes: profile.md
  - The AV domain: av.md
  - Bring your own network: own-network.md
  - Scenario files: scenarios.md
  - Gymnasium envs and RL libraries: envs.md
  - Continuous worlds and fidelity: worlds.md
  - Batch runs and reports: batch.md
  - Running a study with people: study.md
  - Known limits: limits.md
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
validation:
  nav:
    omitted_files: info
  links:
    not_found: warn
    absolute_links: warn
    unrecognized_links: warn
