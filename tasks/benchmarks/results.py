"""The result files' provenance fields, kept importable here for the benchmarks: the code lives
in :mod:`tasks.runtime.provenance`, which the experiments' diagnostics share."""
from tasks.runtime.provenance import ROOT, ep2t_digest, provenance

__all__ = ["ROOT", "ep2t_digest", "provenance"]
