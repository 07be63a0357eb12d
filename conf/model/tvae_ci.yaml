# TVAE CI (conditional independence): the decoder sees only z.
defaults:
  - tvae
  - _self_
conditional_independence: true
