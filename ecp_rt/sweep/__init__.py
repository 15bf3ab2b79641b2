"""Closed-loop sweeps over a population of rigs: the spec (:mod:`.spec`), one run (:mod:`.runner`),
parallel execution (:mod:`.engine`), strict metrics (:mod:`.metrics`), the results table and
summary (:mod:`.table`) and figures (:mod:`.figures`)."""
