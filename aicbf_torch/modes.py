"""The control modes a run can take; :meth:`~aicbf_torch.scenarios.ScenarioConfig.controller_config` maps a
mode to the controller's barrier."""

MODES = ("none", "cbf", "aicbf", "oracle", "raicbf", "rcbf")
"""``none``: nominal control only; ``cbf``: the barrier on the estimates without margin; ``aicbf``: with the
estimation margin; ``oracle``: the barrier on the true external states and dynamics (no estimation);
``raicbf``: robust rows on the measured positions with the learned model's acceleration and online error
bounds; ``rcbf``: the same rows with fixed worst-case bounds and no learning."""
ROBUST_MODES = ("raicbf", "rcbf")
"""The modes whose rows are the robust position rows on measured outputs."""
PAPER_MODES = ("none", "cbf", "aicbf")
"""The three modes of the paper's Fig. 11."""
