"""The report CLIs: seeds, stress, curves, combine, generalization and scale plots, made from the results of
`cpo_agent.algorithms` (training runs and evaluation JSON)."""
