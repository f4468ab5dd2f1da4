"""`opa eval adaptation`: the paper's comparison of adaptation methods (docs/baselines.md)."""
