"""TREND's processes: thin shells around ``trend_core`` (CLI, and later bus/actor/learner/labeller)."""
