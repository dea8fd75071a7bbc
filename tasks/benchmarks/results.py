"""The result files' provenance fields, kept importable here for the benchmarks: the code lives
in :mod:`tasks.core.provenance`, which the experiments' diagnostics share."""
from tasks.core.provenance import ROOT, ep2t_digest, provenance

__all__ = ["ROOT", "ep2t_digest", "provenance"]
