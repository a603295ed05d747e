"""QP formulations: the row layout every one shares (:mod:`.layout`), the stages as data
(:mod:`.stages`), the interface (:mod:`.base`), one module per formulation with its numpy
reference (:mod:`.condensed`, :mod:`.condensed_ltv`), and their table (:mod:`.registry`)."""
