"""The TD-based baselines of the paper's comparison (Sec. 5.1): CORRO (corro.py) and CSRO
(csro.py), z-conditioned TD3+BC (td_agent.py), their stages (pipeline.py) and configs
(config.py). Selected with `--algo corro|csro`; the results have the DT family's format."""
