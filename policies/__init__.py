"""Policies: the OPA graph policy (model, synthetic data, training, adaptation, metres-facing agent),
baselines, IK and trajectory optimisation. Modules import their heavy dependencies themselves; this
package imports nothing. See docs/policy.md for the OPA API (`policies.opa.agent.OPAAgent`,
`policies.opa.adapt.adapt`, `policies.opa.checkpoint_io.load_policy`)."""
