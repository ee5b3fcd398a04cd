# How far `make check-repro` lets each metric of a run sit from the committed one
# (nphm_core/pipeline/reproducibility.py; fnmatch on "<stage>.<key>...", first match wins;
# timings are not compared). On the machine that made the committed run every metric
# repeats to the bit (two fresh clones, every output hash equal). These tolerances are for
# another CPU or BLAS. They come from two measurements. (1) The whole pipeline run twice on
# one machine (AMD EPYC with AVX-512, 2 cores, base.threads 1), once as is (torch AVX-512
# kernels, OpenBLAS picking its own) and once with ATEN_CPU_CAPABILITY=avx2 MKL_CBWR=AVX2
# OPENBLAS_CORETYPE=Haswell. (2) A fresh clone of fe58143 run on another CPU, an AMD EPYC of
# family 23 (Zen 1: AVX2, no AVX-512), against the committed run of 07a1c9e from the first
# machine (the same computation: the code between them leaves every output as it was).
# `measured` is the larger of the two largest differences of the rule's metrics; each
# tolerance is about twice it, rounded up. The scanner's surfaces already differ in their
# last bits in both, so every later figure starts from other inputs: what moves most is what
# trains or fits from them (NPM, whole heads). The second moved the detected landmarks, and
# what depends on them, far more than the first: numpy picks its own SIMD kernels (AVX-512
# there, AVX2 here), which the first measurement's variables do not reach (on one machine,
# switching numpy's AVX2 kernels off with NPY_DISABLE_CPU_FEATURES already changes the bits
# of the synthetic model's shape directions).
# Cross-check: a run of dd81f9e here against 97094ab's committed metrics (made on another
# CPU, before base.threads and the atan2 change) is within every one of these tolerances.
default:
  abs: 0.0
  why: "counts, the detector's confidences and the choices (PCA ridge weights): equal in both measurements"
rules:
  - match: "landmarks.confidence_*"
    abs: 1.0e-4
    measured: 0.0
    why: "MediaPipe gave the same bits under both kernel sets; a little room for another TFLite kernel"
  - match: "backproject.dropped.*"
    abs: 4
    measured: 2
    why: "landmarks dropped per reason, of 24 x 68: one at a silhouette or grazing limit flips when the 2D landmarks move by a fraction of a pixel (the second measurement)"
  - match: "backproject.*mm_p95"
    abs: 0.4
    measured: 0.199
    why: "95th percentiles of the landmark errors (mm): the tail of 2D landmarks that moved by a fraction of a pixel (the second measurement; 1.2e-14 in the first)"
  - match: "backproject.*mm*"
    abs: 0.006
    measured: 0.00244
    why: "medians of the landmark errors and the calibration shift (mm): the detected 2D landmarks moved (the second measurement; 1.2e-14 in the first)"
  - match: "rigid_align.*"
    abs: 0.08
    measured: 0.0353
    why: "a closed-form similarity on landmarks that moved with the detection (mm, deg, %; the second measurement, 1.8e-14 in the first)"
  - match: "sample_sdf.face_share"
    abs: 5.0e-4
    measured: 1.1e-4
    why: "a share of sampled points, moved by the registration it samples"
  - match: "flame_fit.*_deg_*"
    abs: 0.05
    measured: 0.014
    why: "the fitted canonical rotation (deg), an optimisation from slightly other scans"
  - match: "flame_fit.*"
    abs: 0.05
    measured: 0.020
    why: "the joint fit's distances (mm) and scale (%)"
  - match: "arap_refine.*share"
    abs: 0.002
    measured: 2.8e-4
    why: "a share of face vertices more than 1 mm off the scan"
  - match: "arap_refine.*"
    abs: 0.02
    measured: 0.0082
    why: "the refined registration's distances (mm)"
  - match: "tune_pca.*.face_chamfer_l1_mm.*"
    abs: 0.08
    measured: 0.036
    why: "validation Chamfer (mm) of the PCA fits at each ridge weight"
  - match: "train_*.final_loss.*"
    rel: 0.5
    measured: 0.0021
    why: "the last step's loss terms: up to 23 % of their value apart (NPM's code term), training from other inputs"
  - match: "train_expression*.held_back_error_mm_*"
    abs: 0.12
    measured: 0.057
    why: "the deformation's error on held-back pairs (mm)"
  - match: "train_identity*.mesh_evaluations_share"
    abs: 0.003
    measured: 0.0015
    why: "the share of SDF evaluations the coarse-to-fine meshing needs"
  - match: "train_identity_npm.npm.*chamfer_l1_mm"
    abs: 0.4
    measured: 0.18
    why: "NPM's training reconstructions (mm): one global MLP on 6 subjects, the figure that moves most"
  - match: "train_identity_npm.npm.*fscore_*"
    abs: 0.25
    measured: 0.12
    why: "NPM's training reconstructions, F-scores"
  - match: "train_identity*.*chamfer_l1_mm"
    abs: 0.08
    measured: 0.033
    why: "NPHM's and Global PCA's training reconstructions (mm)"
  - match: "train_identity*.*fscore_*"
    abs: 0.025
    measured: 0.0109
    why: "NPHM's and Global PCA's training reconstructions, F-scores"
  - match: "train_identity*.*normal_consistency"
    abs: 0.005
    measured: 0.00227
    why: "training reconstructions, normal consistency"
  - match: "evaluate.head.*.chamfer_l1_mm"
    abs: 0.35
    measured: 0.16
    why: "whole-head Chamfer of the depth-map fits (mm): the back of the head is unseen, so a fit from other weights closes it elsewhere"
  - match: "evaluate.*.npm.chamfer_l1_mm"
    abs: 0.25
    measured: 0.11
    why: "NPM's face Chamfer (mm): the fit of its less constrained code moves most"
  - match: "evaluate.*.imface.chamfer_l1_mm"
    abs: 0.25
    measured: 0.0061
    why: "the ImFace-style face Chamfer (mm). Added after the two-kernel run; measured by rerunning only its training and the fits under the second kernels from the same upstream data (NPM's fits moved 0.0015 there, against 0.11 in the whole run): it has NPM's tolerance, as its identity network and identity fit are NPM's"
  - match: "evaluate.*.chamfer_l1_mm"
    abs: 0.08
    measured: 0.0361
    why: "face Chamfer of the other methods' fits (mm)"
  - match: "evaluate.head.*.chamfer_l1_mm_ci95.*"
    abs: 0.7
    measured: 0.291
    why: "bounds of the whole-head Chamfer's 95 % interval (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.045 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.npm.chamfer_l1_mm_ci95.*"
    abs: 0.5
    measured: 0.0457
    why: "bounds of NPM's face Chamfer interval (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.0015 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.imface.chamfer_l1_mm_ci95.*"
    abs: 0.5
    measured: 0.0558
    why: "bounds of the ImFace-style face Chamfer interval (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.0012 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.chamfer_l1_mm_ci95.*"
    abs: 0.12
    measured: 0.0555
    why: "bounds of the other methods' face Chamfer intervals (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.0038 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.npm.fscore_*"
    abs: 0.07
    measured: 0.034
    why: "NPM's F-scores"
  - match: "evaluate.*.imface.fscore_*"
    abs: 0.07
    measured: 0.0166
    why: "the ImFace-style F-scores: NPM's tolerance, measured as its Chamfer's"
  - match: "evaluate.*.fscore_*"
    abs: 0.05
    measured: 0.026
    why: "the other methods' F-scores"
  - match: "evaluate.*.normal_consistency"
    abs: 0.003
    measured: 0.0013
    why: "normal consistency of the fits"
