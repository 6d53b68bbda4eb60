# recipes/train_caps.py: the pipeline configuration with base=caps by default.
defaults:
  - pipeline
  - override base: caps
  - _self_
