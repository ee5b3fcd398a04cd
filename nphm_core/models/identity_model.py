"""A trained identity model as the stages downstream and the API read it: its network and
training codes, numpy SDFs and marching-cubes meshes of a code, codes drawn like the
training ones."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch

from nphm_core.models.anchors import AnchorLayout
from nphm_core.models.config import IdentityModelParams
from nphm_core.models.identity_network import IdentityNetwork
from nphm_core.models.marching import ExtractedMesh, extract_mesh
from nphm_core.models.training import TrainingError, load_checkpoint
from nphm_core.pipeline.layout import Layout
from nphm_core.pipeline.runner import fingerprint


@dataclasses.dataclass
class IdentityModel:
    """A trained identity model, loaded for the stages downstream."""

    network: IdentityNetwork
    codes: torch.Tensor  # (S, D) training codes
    subjects: list[str]
    bounds: np.ndarray  # (2, 3)
    fingerprint: str  # of the training run that wrote the checkpoint, and its step


def load_identity_model(layout: Layout, model: str, device: torch.device | str = "cpu") -> IdentityModel:
    """The trained network and codes of ``model`` (a missing artifact raises, naming it)."""
    description_path = layout.model_description("identity", model)
    try:
        description = json.loads(description_path.read_text())
        anchors = AnchorLayout.load(layout.anchor_layout(model))
    except (OSError, ValueError) as error:
        raise TrainingError(
            f"{description_path}: identity model of '{model}' missing or unreadable ({error})"
        ) from None
    state = load_checkpoint(layout.checkpoint("identity", model), device)
    config = IdentityModelParams.model_validate(description["network"])
    network = IdentityNetwork(config, anchors, np.zeros((anchors.count, 3), np.float32))
    network.load_state_dict(state["network"])
    network.to(device).eval()
    codes = state["codes"]["embedding.weight"].to(device)
    return IdentityModel(
        network,
        codes,
        description["subjects"],
        np.asarray(description["bounds"], dtype=np.float32),
        fingerprint(state["fingerprint"], int(state["step"])),
    )


def batched_field(field, device: torch.device, batch: int = 65536):
    """A numpy SDF ``(N, 3) -> (N,)`` from a torch one ``(1, n, 3) -> (1, n)``, evaluated
    ``batch`` points at a time without gradients, for marching cubes."""

    def evaluate(points: np.ndarray) -> np.ndarray:
        out = []
        with torch.no_grad():
            for start in range(0, len(points), batch):
                chunk = torch.as_tensor(points[start : start + batch], device=device, dtype=torch.float32)
                out.append(field(chunk[None])[0].cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    return evaluate


def sdf_function(network: IdentityNetwork, code: torch.Tensor, batch: int = 65536):
    """A numpy SDF ``(N, 3) -> (N,)`` of one identity code, for marching cubes."""
    return batched_field(lambda points: network(points, code[None]), code.device, batch)


def reconstruct(network: IdentityNetwork, code: torch.Tensor, bounds: np.ndarray, resolution: int) -> ExtractedMesh:
    """Marching-cubes mesh of one code's SDF (coarse to fine), canonical frame."""
    return extract_mesh(
        sdf_function(network, code),
        bounds[0],
        bounds[1],
        resolution,
        coarse_resolution=mesh_coarse_resolution(resolution),
    )


def mesh_coarse_resolution(resolution: int, minimum: int = 17) -> int:
    """The coarsest lattice ``(resolution - 1) / 2**k + 1`` of at least ``minimum`` points."""
    coarse = resolution
    while (coarse - 1) % 2 == 0 and (coarse - 1) // 2 + 1 >= minimum:
        coarse = (coarse - 1) // 2 + 1
    return coarse


def sample_codes(codes: torch.Tensor, count: int, seed: int) -> torch.Tensor:
    """(count, D) codes from a diagonal Gaussian fitted to the training codes."""
    generator = torch.Generator().manual_seed(seed)
    mean, std = codes.mean(dim=0), codes.std(dim=0) if len(codes) > 1 else torch.zeros_like(codes[0])
    noise = torch.randn((count, codes.shape[1]), generator=generator).to(codes.device)
    return mean + noise * std
