"""QP solver backends of the generated C: the interface (:mod:`.base`), one module per backend
(:mod:`.active_set` with its numpy twin :mod:`.qp_dense`, :mod:`.osqp`), and their table
(:mod:`.registry`)."""
