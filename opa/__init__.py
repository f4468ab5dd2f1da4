"""Application layer of the OPA project: the `opa` command line, the closed-loop runner and evaluations.

Data flows one way: env (opa_tasks) -> perception -> scene graph -> policy (policies) -> IK -> env action.
This package composes those pieces; it holds no task, perception or policy logic of its own.
"""
