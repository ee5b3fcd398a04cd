"""The one place that names every artifact of the pipeline (DeepSDF's "workspace" idea).

    data/<stage>/<subject>/<expression>/<artifact>   per-scan artifacts
    data/<stage>/report.json                         per-item status of a stage
    runs/<stage>/...                                  this machine's wall times and file times of those records
    data/ground_truth/<subject>/<expression>/...      simulated-scanner truth (metrics only)
    metrics/<stage>.json                              DVC metrics
    previews/<stage>/<subject>_<expression>.png       pictures to look at

Nothing else in the project builds artifact paths by hand.
"""

from __future__ import annotations

import dataclasses
import re
import unicodedata
from pathlib import Path

STAGES = ("acquire", "render", "landmarks", "backproject", "rigid_align", "flame_fit", "arap_refine")
"""Per-scan stages in pipeline order; ``tools.inspect_scan`` walks them (later stages add themselves)."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def safe_name(name: str) -> str:
    """An id part for a folder name the layout cannot hold as it is: accents dropped
    (``Zoë`` -> ``Zoe``), every other character outside letters, digits, ``_ - .`` -> ``_``,
    a leading one of ``_ - .`` removed; ``""`` when nothing is left."""
    ascii_name = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode()
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", ascii_name).lstrip("_.-")


@dataclasses.dataclass(frozen=True, order=True)
class ScanId:
    """One scan: a subject and one of its expressions, written ``subject/expression``."""

    subject: str
    expression: str

    def __post_init__(self) -> None:
        for part in (self.subject, self.expression):
            if not _NAME.match(part):
                raise ValueError(f"invalid scan id part {part!r}: use letters, digits, '_', '-', '.'")

    def __str__(self) -> str:
        return f"{self.subject}/{self.expression}"

    @classmethod
    def parse(cls, text: str) -> ScanId:
        parts = text.strip("/").split("/")
        if len(parts) != 2:
            raise ValueError(f"expected <subject>/<expression>, got {text!r}")
        return cls(*parts)


@dataclasses.dataclass(frozen=True, order=True)
class SubjectId:
    """One subject (per-subject stages map over these)."""

    subject: str

    def __post_init__(self) -> None:
        if not _NAME.match(self.subject):
            raise ValueError(f"invalid subject id {self.subject!r}")

    def __str__(self) -> str:
        return self.subject


@dataclasses.dataclass(frozen=True)
class Layout:
    """Artifact paths under a project root."""

    root: Path

    # Stages and their folders -----------------------------------------------------------
    def stage_dir(self, stage: str) -> Path:
        return self.root / "data" / stage

    def scan_dir(self, stage: str, scan: ScanId) -> Path:
        return self.stage_dir(stage) / scan.subject / scan.expression

    def record(self, stage: str, scan: ScanId) -> Path:
        """Per-item status record, written as soon as the item finishes."""
        return self.scan_dir(stage, scan) / "record.json"

    def subject_dir(self, stage: str, subject: SubjectId) -> Path:
        return self.stage_dir(stage) / subject.subject

    def subject_record(self, stage: str, subject: SubjectId) -> Path:
        """Per-subject status record of a per-subject stage."""
        return self.subject_dir(stage, subject) / "record.json"

    def report(self, stage: str) -> Path:
        return self.stage_dir(stage) / "report.json"

    def run_log(self, artifact: Path) -> Path:
        """Where this machine's measurements of a record or report under ``data/`` go (its
        wall times and its outputs' modification times): the same path under ``runs/``,
        which neither git nor DVC tracks, so that ``data/`` holds only what the inputs
        determine and its DVC hashes repeat from run to run."""
        return self.root / "runs" / Path(artifact).relative_to(self.root / "data")

    def metrics(self, stage: str) -> Path:
        return self.root / "metrics" / f"{stage}.json"

    def headline_metrics(self, method: str) -> Path:
        """One evaluated method's headline figures, a row of ``dvc metrics show``."""
        return self.root / "metrics" / "headline" / f"{method}.json"

    def preview_dir(self, stage: str) -> Path:
        return self.root / "previews" / stage

    def preview(self, stage: str, scan: ScanId) -> Path:
        return self.preview_dir(stage) / f"{scan.subject}_{scan.expression}.png"

    def contact_sheet(self, scan: ScanId) -> Path:
        return self.root / "previews" / "inspect" / f"{scan.subject}_{scan.expression}.png"

    def scan_viewer(self, scan: ScanId) -> Path:
        """``tools.inspect_scan --html``: the scan, its landmarks and fits in 3D, beside its contact sheet."""
        return self.contact_sheet(scan).with_suffix(".html")

    # scan_manifest ------------------------------------------------------------------------
    def folder_manifest(self) -> Path:
        """The folder source's checked listing (:mod:`nphm_core.sources.folder_manifest`),
        which ``acquire`` declares to DVC in place of ``data.root``."""
        return self.stage_dir("scan_manifest") / "manifest.json"

    def folder_hashes(self) -> Path:
        """This machine's cache of the folder's file hashes, by device, inode, size and time."""
        return self.run_log(self.folder_manifest()).with_name("hashes.json")

    # acquire ------------------------------------------------------------------------------
    def scan_mesh(self, scan: ScanId) -> Path:
        """Raw scan, scanner frame and units, binary PLY with vertex colours."""
        return self.scan_dir("acquire", scan) / "scan.ply"

    def template_model(self) -> Path:
        """FLAME-format model whose mean face defines the canonical frame."""
        return self.stage_dir("acquire") / "template_model.pkl"

    def template_record(self) -> Path:
        """What the template model was built from (a key and the file's hash), so that an
        unchanged one is kept rather than built again."""
        return self.stage_dir("acquire") / "template_model.json"

    def ground_truth_dir(self) -> Path:
        return self.root / "data" / "ground_truth"

    def ground_truth_source(self) -> Path:
        """Which source the truth folder belongs to and whether it holds any truth; written
        for every source, so the folder DVC declares always exists."""
        return self.ground_truth_dir() / "source.json"

    def ground_truth(self, scan: ScanId) -> Path:
        """Scanner truth of one scan; read only by metrics, never by a stage's computation."""
        return self.ground_truth_dir() / scan.subject / scan.expression / "truth.npz"

    # render -------------------------------------------------------------------------------
    def render_rgb(self, scan: ScanId) -> Path:
        return self.scan_dir("render", scan) / "rgb.png"

    def render_depth(self, scan: ScanId) -> Path:
        """(H, W) float32 depth along the optical axis, scan units; 0 where nothing was hit."""
        return self.scan_dir("render", scan) / "depth.npy"

    def camera(self, scan: ScanId) -> Path:
        return self.scan_dir("render", scan) / "camera.json"

    # landmarks / backproject / rigid_align -----------------------------------------------
    def landmarks_2d(self, scan: ScanId) -> Path:
        return self.scan_dir("landmarks", scan) / "landmarks2d.json"

    def retried_view(self, scan: ScanId, part: str) -> Path:
        """The view the landmarks were found on when it is not the render stage's
        (``part``: ``rgb.png``, ``depth.npy`` or ``camera.json``, as in ``data/render``)."""
        return self.scan_dir("landmarks", scan) / f"view_{part}"

    def landmark_calibration(self) -> Path:
        """The detector's offsets from the template's landmarks (``landmarks`` stage)."""
        return self.stage_dir("landmarks") / "calibration.json"

    def landmarks_3d(self, scan: ScanId) -> Path:
        return self.scan_dir("backproject", scan) / "landmarks3d.json"

    def transform(self, scan: ScanId) -> Path:
        """rigid_align's similarity raw scan -> landmark frame (the scan's landmarks onto the
        mean face's): x' = s R x + t."""
        return self.scan_dir("rigid_align", scan) / "transform.json"

    # flame_fit ----------------------------------------------------------------------------
    def flame_mesh(self, scan: ScanId) -> Path:
        """The fitted model mesh (the model's topology), canonical frame (see
        :meth:`canonical_transform`)."""
        return self.scan_dir("flame_fit", scan) / "flame.ply"

    def flame_scan_params(self, scan: ScanId) -> Path:
        return self.scan_dir("flame_fit", scan) / "fit.json"

    def canonical_transform(self, scan: ScanId) -> Path:
        """The similarity raw scan -> NPHM canonical frame every later stage uses:
        rigid_align's, refined by the FLAME fit with the subject's identity."""
        return self.scan_dir("flame_fit", scan) / "transform.json"

    def hair_mask(self, scan: ScanId) -> Path:
        """(N,) bool per raw scan vertex: hair or non-skin, kept out of the data terms."""
        return self.scan_dir("flame_fit", scan) / "hair_mask.npy"

    def flame_identity(self, subject: SubjectId) -> Path:
        return self.subject_dir("flame_fit", subject) / "identity.json"

    # arap_refine --------------------------------------------------------------------------
    def registration(self, scan: ScanId) -> Path:
        """The refined registration (shared topology), canonical frame."""
        return self.scan_dir("arap_refine", scan) / "registration.ply"

    def registration_topology(self) -> Path:
        """Faces, face mask and landmark embedding of the registration topology."""
        return self.stage_dir("arap_refine") / "topology.npz"

    # sample_sdf ---------------------------------------------------------------------------
    def surface_samples(self, subject: SubjectId, part: str) -> Path:
        """(N, 6) float32 [point, normal] on the canonical scan, canonical frame, NPHM units,
        rows shuffled; ``part`` is ``face`` or ``non_face``."""
        return self.subject_dir("sample_sdf", subject) / f"surface_{part}.npy"

    def posed_surface_samples(self, subject: SubjectId) -> Path:
        """(E, N, 6) float32 [point, normal] on each registered expression's scan (the
        manifest's order), canonical frame, NPHM units, face and non-face rows shuffled."""
        return self.subject_dir("sample_sdf", subject) / "surface_posed.npy"

    def expression_pairs(self, subject: SubjectId) -> Path:
        """(E, P, 6) float32 [neutral point, posed point] per expression, rows shuffled."""
        return self.subject_dir("sample_sdf", subject) / "pairs.npy"

    def sample_manifest(self, subject: SubjectId) -> Path:
        """Counts, expression order and anchor targets of a subject's samples."""
        return self.subject_dir("sample_sdf", subject) / "samples.json"

    # train_pca ----------------------------------------------------------------------------
    def pca_model(self, name: str) -> Path:
        """A linear baseline (``global_pca`` or ``local_pca``): identity and expression."""
        return self.stage_dir("train_pca") / f"{name}.npz"

    def validation_pca_model(self, name: str) -> Path:
        """A linear baseline fitted without the validation subjects (stage ``tune_pca``)."""
        return self.stage_dir("tune_pca") / f"{name}.npz"

    def pca_regularisation(self) -> Path:
        """The ridge weight of each linear baseline's fit, chosen on validation subjects."""
        return self.stage_dir("tune_pca") / "regularisation.json"

    # training (one folder per stage and model) -------------------------------------------
    def training_stage(self, phase: str, model: str) -> str:
        """Stage name of training ``phase`` (identity / expression) of ``model``: the NPHM
        model trains in ``train_<phase>``, others in ``train_<phase>_<model>``."""
        return f"train_{phase}" if model == "nphm" else f"train_{phase}_{model}"

    def training_dir(self, phase: str, model: str) -> Path:
        return self.stage_dir(self.training_stage(phase, model))

    def checkpoint(self, phase: str, model: str) -> Path:
        """Network, codes, optimiser state and step; a killed run resumes from it."""
        return self.training_dir(phase, model) / "checkpoint.pt"

    def anchor_layout(self, model: str) -> Path:
        return self.training_dir("identity", model) / "anchors.npz"

    def model_description(self, phase: str, model: str) -> Path:
        """JSON: the network config, the item (subject or scan) order of the code table in
        the checkpoint, and the bounding box of the training data."""
        return self.training_dir(phase, model) / "model.json"

    def training_log_dir(self, phase: str, model: str) -> Path:
        """DVCLive folder of a training stage (``dvc plots show`` draws its curves)."""
        return self.root / "dvclive" / self.training_stage(phase, model)

    def reconstruction(self, model: str, subject: SubjectId) -> Path:
        """Marching-cubes mesh of a training identity, canonical frame."""
        return self.training_dir("identity", model) / "reconstructions" / f"{subject.subject}.ply"

    def training_preview(self, model: str, name: str) -> Path:
        """PNG of an identity model: ``reconstructions`` (training subjects) or ``samples``."""
        return self.preview_dir(self.training_stage("identity", model)) / f"{name}.png"

    # evaluate -----------------------------------------------------------------------------
    def evaluation_input(self, scan: ScanId) -> Path:
        """The fitting input: (N, 3) depth points, normals and (68, 3) landmarks, canonical frame."""
        return self.scan_dir("evaluate", scan) / "input.npz"

    def evaluation_mesh(self, scan: ScanId, method: str) -> Path:
        """A method's reconstruction of a held-out scan, canonical frame."""
        return self.scan_dir("evaluate", scan) / f"{method}.ply"

    def evaluation_viewer(self, scan: ScanId) -> Path:
        """A held-out scan in 3D: its depth points, every method's fit and the scan (HTML)."""
        return self.scan_dir("evaluate", scan) / "view.html"

    def evaluation_codes(self, scan: ScanId, method: str) -> Path:
        """The codes (or coefficients) a method fitted to a held-out scan, beside its mesh:
        JSON, name -> values (``identity``, ``expression``; FLAME: ``shape``, ``jaw_axis_angle``)."""
        return self.scan_dir("evaluate", scan) / f"{method}_codes.json"

    def report_dir(self) -> Path:
        return self.root / "reports"

    def evaluation_report(self) -> Path:
        return self.report_dir() / "evaluation.md"

    def evaluation_figure(self) -> Path:
        return self.report_dir() / "evaluation.png"
