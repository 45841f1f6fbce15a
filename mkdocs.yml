site_name: funnel-arm
site_description: >-
  A Gymnasium benchmark for output tracking of a non-minimum phase robot arm, with the funnel
  controllers of Berger & Lanza (IFAC 2021) and RL agents
repo_name: funnel-arm
docs_dir: docs
exclude_docs: |
  hooks/

validation:
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow

hooks:
  # Every nav entry "api/<module>.md" without a file of its own becomes a page "::: <module>".
  - docs/hooks/api_pages.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/rst_docstrings.py:RstDocstrings
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 1
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

nav:
  - Home: index.md
  - The environment: environment.md
  - The model and its derivation: model.md
  - Controllers and the paper's case study: controllers.md
  - Vector env and stable-baselines3: vector.md
  - RL agents and results: rl.md
  - Training and agents: agents.md
  - Safe RL:
      - Residual agents and shields: safe-rl.md
      - The safety filters: safety-filters.md
      - What the filters guarantee: safety-guarantees.md
      - Attacks on the filters: attacks.md
      - How the filter checks a torque: filter-internals.md
  - Speed: speed.md
  - Results that reproduce on any CPU: reproducibility.md
  - Robustness:
      - Robustness sweeps: robustness.md
      - Robustness results: robustness-results.md
  - Results over seeds:
      - Sweeps and statistics: results.md
      - Seed results: results-seeds.md
      - "Seed results: the robust filter": results-seeds-robust.md
  - Tuning:
      - Tuning hyperparameters: tuning.md
      - Tuning studies: tuning-studies.md
  - "The ceiling: oracle and MPC": ceiling.md
  - The MPC: mpc.md
  - "A network distilled from the MPC": distill.md
  - API reference:
      - Overview: api/index.md
      - funnel_env:
          - funnel_env.env: api/funnel_env.env.md
          - funnel_env.config: api/funnel_env.config.md
          - funnel_env.imperfections: api/funnel_env.imperfections.md
          - funnel_env.vector: api/funnel_env.vector.md
          - funnel_env.scenarios: api/funnel_env.scenarios.md
          - funnel_env.params: api/funnel_env.params.md
          - funnel_env.reference: api/funnel_env.reference.md
          - funnel_env.funnels: api/funnel_env.funnels.md
          - funnel_env.disturbances: api/funnel_env.disturbances.md
          - funnel_env.metrics: api/funnel_env.metrics.md
          - funnel_env.kernels: api/funnel_env.kernels.md
          - funnel_env.dynamics: api/funnel_env.dynamics.md
          - funnel_env.backends: api/funnel_env.backends.md
          - funnel_env.extras: api/funnel_env.extras.md
          - funnel_env.jitcache: api/funnel_env.jitcache.md
          - funnel_env.numerics: api/funnel_env.numerics.md
          - funnel_env.errors: api/funnel_env.errors.md
          - funnel_env.checks: api/funnel_env.checks.md
      - baselines:
          - baselines: api/baselines.md
          - baselines.base: api/baselines.base.md
          - baselines.funnel: api/baselines.funnel.md
          - baselines.policies: api/baselines.policies.md
          - baselines.reproduce: api/baselines.reproduce.md
          - baselines.symbolic: api/baselines.symbolic.md
          - baselines.oracle: api/baselines.oracle.md
          - baselines.mpc: api/baselines.mpc.md
          - baselines.mpc_rt: api/baselines.mpc_rt.md
      - baselines.safety:
          - baselines.safety: api/baselines.safety.md
          - baselines.safety.spec: api/baselines.safety.spec.md
          - baselines.safety.residual: api/baselines.safety.residual.md
          - baselines.safety.filters: api/baselines.safety.filters.md
          - baselines.safety.registry: api/baselines.safety.registry.md
          - baselines.safety.shield: api/baselines.safety.shield.md
          - baselines.safety.lookahead: api/baselines.safety.lookahead.md
          - baselines.safety.lookahead.loop: api/baselines.safety.lookahead.loop.md
          - baselines.safety.lookahead.kernels: api/baselines.safety.lookahead.kernels.md
          - baselines.safety.lookahead.lockstep: api/baselines.safety.lookahead.lockstep.md
          - baselines.safety.lookahead.compiled: api/baselines.safety.lookahead.compiled.md
          - baselines.safety.lookahead.numpy_backend: api/baselines.safety.lookahead.numpy_backend.md
          - baselines.safety.wrappers: api/baselines.safety.wrappers.md
      - runner:
          - runner.rollout: api/runner.rollout.md
          - runner.agents: api/runner.agents.md
          - runner.inference: api/runner.inference.md
          - runner.netpolicy: api/runner.netpolicy.md
          - runner.weights: api/runner.weights.md
          - runner.seeds: api/runner.seeds.md
          - runner.files: api/runner.files.md
      - train:
          - train.trainer: api/train.trainer.md
          - train.callbacks: api/train.callbacks.md
          - train.run_config: api/train.run_config.md
          - train.runs: api/train.runs.md
          - train.config: api/train.config.md
          - train.sb3_vec: api/train.sb3_vec.md
          - train.safe_vec: api/train.safe_vec.md
          - train.distill: api/train.distill.md
          - train.convert: api/train.convert.md
      - funnel_arm.experiments:
          - funnel_arm.experiments.evaluate: api/funnel_arm.experiments.evaluate.md
          - funnel_arm.experiments.compare: api/funnel_arm.experiments.compare.md
          - funnel_arm.experiments.robustness: api/funnel_arm.experiments.robustness.md
          - funnel_arm.experiments.sweep: api/funnel_arm.experiments.sweep.md
          - funnel_arm.experiments.verify: api/funnel_arm.experiments.verify.md
          - funnel_arm.experiments.aggregate: api/funnel_arm.experiments.aggregate.md
          - funnel_arm.experiments.tune: api/funnel_arm.experiments.tune.md
          - funnel_arm.experiments.oracle: api/funnel_arm.experiments.oracle.md
          - funnel_arm.experiments.attack: api/funnel_arm.experiments.attack.md
          - funnel_arm.experiments.executor: api/funnel_arm.experiments.executor.md
      - funnel_arm:
          - funnel_arm.plots: api/funnel_arm.plots.md
