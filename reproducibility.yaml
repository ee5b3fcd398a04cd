# How far `make check-repro` lets each metric of a run sit from the committed one
# (nphm_core/pipeline/reproducibility.py; fnmatch on "<stage>.<key>...", first match wins;
# timings are not compared). On the machine that made the committed run every metric
# repeats to the bit (two fresh clones, every output hash equal). These tolerances are for
# another CPU or BLAS. They come from one measurement: the whole pipeline run twice on one
# machine (AMD EPYC, 2 cores, base.threads 1), once as is (torch AVX-512 kernels, OpenBLAS
# picking its own) and once with ATEN_CPU_CAPABILITY=avx2 MKL_CBWR=AVX2
# OPENBLAS_CORETYPE=Haswell. `measured` is the largest difference of the rule's metrics
# between the two; each tolerance is about twice it, rounded up. The scanner's surfaces
# already differ in their last bits under the second kernels, so every later figure starts
# from other inputs: what moves most is what trains or fits from them (NPM, whole heads).
# Cross-check: a run of dd81f9e here against 97094ab's committed metrics (made on another
# CPU, before base.threads and the atan2 change) is within every one of these tolerances.
default:
  abs: 0.0
  why: "counts, the detector's outputs and the choices (PCA ridge weights): equal under both kernel sets"
rules:
  - match: "landmarks.confidence_*"
    abs: 1.0e-4
    measured: 0.0
    why: "MediaPipe gave the same bits under both kernel sets; a little room for another TFLite kernel"
  - match: "backproject.*mm*"
    abs: 1.0e-4
    measured: 1.2e-14
    why: "ray casting and the similarity: rounding only (mm)"
  - match: "rigid_align.*"
    abs: 1.0e-4
    measured: 1.8e-14
    why: "a closed-form similarity on the same landmarks: rounding only (mm, deg, %)"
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
    abs: 0.08
    measured: 0.038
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
    abs: 0.02
    measured: 0.0095
    why: "NPHM's and Global PCA's training reconstructions, F-scores"
  - match: "train_identity*.*normal_consistency"
    abs: 0.002
    measured: 4.7e-4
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
    measured: 0.0012
    why: "the ImFace-style face Chamfer (mm). Added after the two-kernel run; measured by rerunning only its training and the fits under the second kernels from the same upstream data (NPM's fits moved 0.0015 there, against 0.11 in the whole run): it has NPM's tolerance, as its identity network and identity fit are NPM's"
  - match: "evaluate.*.chamfer_l1_mm"
    abs: 0.04
    measured: 0.019
    why: "face Chamfer of the other methods' fits (mm)"
  - match: "evaluate.head.*.chamfer_l1_mm_ci95.*"
    abs: 0.7
    measured: 0.09
    why: "bounds of the whole-head Chamfer's 95 % interval (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.045 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.npm.chamfer_l1_mm_ci95.*"
    abs: 0.5
    measured: 0.0031
    why: "bounds of NPM's face Chamfer interval (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.0015 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.imface.chamfer_l1_mm_ci95.*"
    abs: 0.5
    measured: 0.0032
    why: "bounds of the ImFace-style face Chamfer interval (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.0012 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.chamfer_l1_mm_ci95.*"
    abs: 0.08
    measured: 0.0077
    why: "bounds of the other methods' face Chamfer intervals (mm): measured by rerunning tune_pca and evaluate alone under the second kernels from the same upstream data (added after the two-kernel run); there the bounds moved about twice as far as the means (0.0038 mm), so the tolerance is twice the mean's"
  - match: "evaluate.*.npm.fscore_*"
    abs: 0.07
    measured: 0.034
    why: "NPM's F-scores"
  - match: "evaluate.*.imface.fscore_*"
    abs: 0.07
    measured: 0.0011
    why: "the ImFace-style F-scores: NPM's tolerance, measured as its Chamfer's"
  - match: "evaluate.*.fscore_*"
    abs: 0.05
    measured: 0.023
    why: "the other methods' F-scores"
  - match: "evaluate.*.normal_consistency"
    abs: 0.003
    measured: 0.0013
    why: "normal consistency of the fits"
