"""QP formulations: the row layout shared by all, and the numpy reference of each (condensed,
condensed LTV)."""
