"""The OPA graph policy: model, synthetic pre-training data and training, one-shot adaptation, the
metres-facing agent, checkpoint files and plots (docs/policy.md). Imports nothing itself."""
