"""The CPO side, one layer per folder: `cpo_agent.algorithms` (PI-TD3, baselines, the oracle, the shield,
training and evaluation; on the physics library only), `cpo_agent.reports` (the CLIs that make the paper's tables
and figures from the algorithms' results), and the two service applications `cpo_agent.service` (the agent) and
`cpo_agent.csms` (the OCPP gateway)."""
