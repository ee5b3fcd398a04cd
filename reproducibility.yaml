# How far `make check-repro` lets each metric of a run sit from the committed one
# (nphm_core/core/reproducibility.py; fnmatch on "<stage>.<key>...", first match wins;
# timings are not compared). On the machine that made the committed run every metric
# repeats to the bit; these tolerances are for another CPU or BLAS.
default:
  abs: 1.0e-6
  why: placeholder
rules: []
