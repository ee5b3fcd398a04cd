"""FLAME's linear blend skinning in torch: batched and differentiable, for model fitting.

Same maths as :func:`nphm_core.scans.morphable.linear_blend_skinning` (the numpy reference):
shape + expression blendshapes, pose correctives on concat_{j>=1}(R_j - I), joint
regression, the kinematic chain, skinning, and landmarks from a barycentric embedding.
Frame and units: those of the model (FLAME frame, metres).
"""
from __future__ import annotations

import numpy as np
import torch

from nphm_core.scans.morphable import MorphableModel


def batch_rodrigues(axis_angle: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (smooth at zero angle)."""
    angle = torch.sqrt((axis_angle**2).sum(-1, keepdim=True) + eps)
    axis = axis_angle / angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis.shape[:-1], 3, 3)
    sin, cos = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(skew)
    return eye + sin * skew + (1.0 - cos) * skew @ skew


class FlameLayer(torch.nn.Module):
    """A morphable model as a torch module, optionally truncated and restricted.

    Args:
        model: the FLAME-format model.
        num_shape: identity components to use (default all); fitting uses fewer than
            generated the data, so the fit is an approximation.
        num_expression: expression components to use (default all).
        vertex_ids: evaluate only these vertices (plus the corners of the landmark
            faces), e.g. the face region during fitting; joints still come from the whole
            mesh (their regression is precomputed on the blendshapes), so the kept
            vertices move exactly as in the full model. ``self.vertex_ids`` lists the kept
            vertices in output order.
        dtype: float32 for fitting, float64 for checks.
    """

    def __init__(
        self,
        model: MorphableModel,
        num_shape: int | None = None,
        num_expression: int | None = None,
        vertex_ids: np.ndarray | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        self.num_shape = model.num_shape if num_shape is None else num_shape
        self.num_expression = model.num_expression if num_expression is None else num_expression
        if not 0 <= self.num_shape <= model.num_shape or not 0 <= self.num_expression <= model.num_expression:
            raise ValueError(
                f"model has {model.num_shape} identity / {model.num_expression} expression components; "
                f"asked for {self.num_shape} / {self.num_expression}"
            )
        as_tensor = lambda array: torch.as_tensor(np.ascontiguousarray(array), dtype=dtype)  # noqa: E731 - local shorthand
        blend_dirs = np.concatenate(
            [model.shapedirs[:, :, : self.num_shape], model.shapedirs[:, :, model.num_shape : model.num_shape + self.num_expression]],
            axis=2,
        )
        regressor = model.j_regressor.toarray()
        has_landmarks = len(model.landmark_faces) > 0
        landmark_corners = model.faces[model.landmark_faces] if has_landmarks else np.zeros((0, 3), np.int64)
        if vertex_ids is None:
            kept = np.arange(model.num_vertices)
        else:
            kept = np.union1d(np.asarray(vertex_ids, dtype=np.int64), landmark_corners.ravel())
        position = np.full(model.num_vertices, -1, dtype=np.int64)
        position[kept] = np.arange(len(kept))
        self.vertex_ids = kept
        self.register_buffer("v_template", as_tensor(model.v_template[kept]))
        self.register_buffer("blend_dirs", as_tensor(blend_dirs[kept]))
        self.register_buffer("posedirs", as_tensor(model.posedirs[kept].reshape(-1, model.posedirs.shape[2]).T))
        self.register_buffer("weights", as_tensor(model.weights[kept]))
        self.register_buffer("joint_template", as_tensor(regressor @ model.v_template))
        self.register_buffer("joint_dirs", as_tensor(np.einsum("jv,vck->jck", regressor, blend_dirs)))
        self.register_buffer("landmark_corners", torch.as_tensor(position[landmark_corners], dtype=torch.long))
        self.register_buffer("landmark_bary", as_tensor(model.landmark_bary))
        self.parents = [int(parent) for parent in model.kintree_parents]

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    def forward(
        self,
        shape: torch.Tensor,
        expression: torch.Tensor,
        pose: torch.Tensor,
        translation: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Posed vertices.

        Args:
            shape: (B, num_shape) identity coefficients.
            expression: (B, num_expression) expression weights.
            pose: (B, 3 J) axis-angle per joint, root first.
            translation: (B, 3) added at the end, or None.

        Returns:
            (B, V, 3) vertices (V = ``len(self.vertex_ids)``).
        """
        batch = pose.shape[0]
        coefficients = torch.cat([shape, expression], dim=1)
        v_shaped = self.v_template + torch.einsum("vck,bk->bvc", self.blend_dirs, coefficients)
        joints = self.joint_template + torch.einsum("jck,bk->bjc", self.joint_dirs, coefficients)
        rotations = batch_rodrigues(pose.reshape(batch, self.num_joints, 3))
        eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
        pose_feature = (rotations[:, 1:] - eye).reshape(batch, -1)
        v_posed = v_shaped + (pose_feature @ self.posedirs).reshape(batch, -1, 3)

        relative = self._relative_transforms(rotations, joints)
        blended = torch.einsum("vj,bjxy->bvxy", self.weights, relative)
        vertices = torch.einsum("bvxy,bvy->bvx", blended[..., :3, :3], v_posed) + blended[..., :3, 3]
        return vertices if translation is None else vertices + translation[:, None, :]

    def _relative_transforms(self, rotations: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        """(B, J, 4, 4) world transforms of the joints, relative to their rest positions."""
        batch = rotations.shape[0]
        offsets = joints.clone()
        offsets[:, 1:] = joints[:, 1:] - joints[:, self.parents[1:]]
        local = torch.zeros(batch, self.num_joints, 4, 4, dtype=rotations.dtype, device=rotations.device)
        local[..., :3, :3] = rotations
        local[..., :3, 3] = offsets
        local[..., 3, 3] = 1.0
        chain = [local[:, 0]]
        for joint in range(1, self.num_joints):
            chain.append(chain[self.parents[joint]] @ local[:, joint])
        world = torch.stack(chain, dim=1)
        rest = torch.einsum("bjxy,bjy->bjx", world[..., :3, :3], joints)
        correction = torch.zeros_like(world)
        correction[..., :3, 3] = rest
        return world - correction

    def landmarks(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B, 68, 3) landmarks of this layer's (B, V, 3) output, from the barycentric embedding."""
        if self.landmark_corners.numel() == 0:
            raise ValueError("this model has no landmark embedding")
        corners = vertices[:, self.landmark_corners]  # (B, 68, 3 corners, 3)
        return torch.einsum("blkc,lk->blc", corners, self.landmark_bary)

