"""A procedural head model in FLAME's format, built from this code alone (no scan data).

:func:`build_synthetic_head_model` makes a bald human head with neck, ears, eyeballs and a
mouth that opens, rigged and parameterised like FLAME, with a painted albedo that
MediaPipe's face mesh detects. It stands in for FLAME or ICT-FaceKit where neither may be
used, and it is deterministic for a given seed.

Frame and units: the FLAME frame (metres, +y up, +z out of the face, +x towards the
subject's left). x = 0 is the symmetry plane; the vertex centroid is at the origin in y
and z (and within a millimetre of it in x). Outer eye corners are 91.4 mm apart, inner
37.2 mm, mouth corners 48.4 mm, the jaw contour ends 145 mm; the nose tip is at z = 0.079.

How the parts are made:

- Geometry: a signed distance function of smooth CSG (ellipsoids, capsules, round cones
  and compact bumps) for cranium, forehead and brow ridge, orbits with lid shells and
  almond-shaped openings, nose with nostrils, cheekbones, lips, chin, jaw, ears and neck.
  It is sampled on a rectilinear grid (0.9 mm over the face, up to 2.5 mm behind),
  meshed by marching cubes and decimated with a quadric edge collapse weighted towards
  the face (pymeshlab; without it, uniformly with fast-simplification) to about 12k
  vertices, closed. Two closed eyeballs (cornea, iris and pupil rings, about 800
  vertices each) sit in the lid shells. A slot between the lips (3 mm open at rest) leads
  to an oral cavity, so rotating the jaw opens the mouth onto a dark interior.
- Rig: FLAME's joints global, neck, jaw, left_eye, right_eye (parents -1, 0, 1, 1, 1),
  regressed from a few vertices each. **Jaw opening is a positive rotation about +x**
  (pose[6] > 0: the chin, in front of the joint, swings down and back); jaw left/right is
  a rotation of the same joint about y. Skinning: lower lip, chin and jaw -> jaw, split
  sharply across the slot and fading over one to a few centimetres across the cheeks,
  behind the jaw joint and down the throat; eyeballs -> eye joints; lower neck -> global;
  the rest -> neck.
- posedirs: zero except a jaw-opening corrective on sin(jaw angle about x): the cheek
  skin around the mouth corners is pulled inwards (up to 4 mm per radian) and the skin
  under the chin forwards (2 mm per radian).
- Identity (the first ``num_shape`` shapedirs components, coefficients ~ N(0, 1)):
  44 designed anatomical variations (overall and anisotropic scale, lower-face
  length, jaw width, chin, nose, cheekbones, brows, forehead, cranium, eye spacing, lips,
  mouth, ears, neck, a few small asymmetries) and seeded random mirror-pair bumps, made
  into orthogonal principal components of decreasing variance by an SVD. Head size
  varies by 3.5-4 % (one standard deviation), nose and chin by a few millimetres.
- Expressions (the remaining components, weights in [0, 1], names in
  ``expression_names``): ARKit-style blendshapes; ``_L`` is the subject's left (+x). Mouth
  shapes move up to 5-8 mm, brows about 4 mm. eyeBlink lowers the upper lid onto the
  lower one (the decimated lids crease a little when closed). Jaw opening and jaw
  left/right are joint rotations, not blendshapes; jawForward is a blendshape.
- Regions: FACE (forehead to chin, ear to ear in front), HEAD (scalp, ears, back), MOUTH
  (slot walls behind the inner lips and the oral cavity), EYE (eyeballs), NECK.
- Albedo: skin with seeded low-frequency variation and redder cheeks, dark brows, red
  lips darkening into the mouth, lash lines, darker nostrils, dark mouth interior, white
  sclera, seeded iris colour, black pupil. No hair is painted.
- Landmarks: iBUG-68 in Multi-PIE order as barycentric points. The 51 inner points sit
  under frontal (x, y) positions that began on the modelled and painted features and were
  then moved to where MediaPipe's face mesh, mapped to iBUG-68 as in NPHM-FACTS.md (pairs
  averaged), puts them on renders of random identities; the contour (0-16) lies on the
  frontal silhouette of cheeks and jaw.

``seed`` drives the random identity components, the skin variation and the iris colour;
the template, rig, expressions and landmarks do not depend on it. A build takes about
5 s on two cores: callers that need the model often should cache it
(:meth:`MorphableModel.save` / :func:`nphm_core.scans.morphable.load_model`).
"""

from nphm_core.sources.synthetic_head.model import build_synthetic_head_model

__all__ = ["build_synthetic_head_model"]
