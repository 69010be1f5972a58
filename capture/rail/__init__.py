"""Linear rails of moving-eye rigs: one interface (:mod:`capture.rail.base`), two backends
(:mod:`~capture.rail.grbl`, :mod:`~capture.rail.tic`), one factory (:mod:`~capture.rail.factory`)."""
