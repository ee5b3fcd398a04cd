"""acquire's template model: built once, kept while its source, seed and code stay."""
from __future__ import annotations

from nphm_core.pipeline.layout import Layout
from nphm_core.sources import acquire
from nphm_core.sources.config import DataParams


class _Model:
    """Stands in for a built model: saving writes its seed's bytes."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def save(self, path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(f"model {self.seed}".encode())


def _counting_builds(monkeypatch) -> list:
    builds = []

    def build(data, root, seed):
        builds.append((data.source, seed))
        return _Model(seed)

    monkeypatch.setattr(acquire, "build_template_model", build)
    return builds


def test_an_unchanged_template_is_kept_and_any_change_builds_it_again(tmp_path, monkeypatch):
    builds = _counting_builds(monkeypatch)
    layout = Layout(tmp_path)
    synthetic = DataParams()
    acquire.write_template_model(layout, synthetic, 0, "code-a")
    acquire.write_template_model(layout, synthetic, 0, "code-a")
    acquire.write_template_model(layout, DataParams(source="folder"), 0, "code-a")  # the same model
    assert builds == [("synthetic", 0)]
    acquire.write_template_model(layout, synthetic, 0, "code-b")  # other code
    acquire.write_template_model(layout, synthetic, 1, "code-b")  # another seed
    assert builds == [("synthetic", 0), ("synthetic", 0), ("synthetic", 1)]
    layout.template_model().write_bytes(b"damaged")  # the file replaced since
    acquire.write_template_model(layout, synthetic, 1, "code-b")
    assert len(builds) == 4 and layout.template_model().read_bytes() == b"model 1"
    layout.template_record().write_text("{not json")
    acquire.write_template_model(layout, synthetic, 1, "code-b")
    assert len(builds) == 5


def test_the_kits_content_is_part_of_the_key(tmp_path, monkeypatch):
    builds = _counting_builds(monkeypatch)
    layout = Layout(tmp_path / "project")
    kit = tmp_path / "kit.npz"
    kit.write_bytes(b"kit v1")
    ict = DataParams(source="ict", ict_path=str(kit))
    acquire.write_template_model(layout, ict, 0, "code")
    acquire.write_template_model(layout, ict, 0, "code")
    kit.write_bytes(b"kit v2")  # the same path, another kit
    acquire.write_template_model(layout, ict, 0, "code")
    assert builds == [("ict", 0), ("ict", 0)]
