"""``--verify`` of the commands that read a field or an asset: every recorded chunk or file
checked against its sha256 before the command runs (reads check presence and size anyway)."""

from __future__ import annotations

from pathlib import Path

from lightstage.core.log import get_logger

log = get_logger(__name__)


def add_argument(p) -> None:
    p.add_argument("--verify", action="store_true",
                   help="check the sha256 of every chunk of the field (or file of the asset) "
                        "before reading it")


def verify(path) -> None:
    """Raise FieldError / AssetError naming the first chunk or file whose checksum differs."""
    path = Path(path)
    if path.is_dir() and (path / "zarr.json").is_file():
        from lightstage.field.store import ReflectanceField
        for warning in ReflectanceField.open(path).verify():
            log.warning("%s: %s", path, warning)
        log.info("verified the checksums of %s", path)
        return
    from lightstage.asset import integrity, layout, read
    root = layout.asset_root(path)
    stage = read.open_stage(root, load_payloads=False)
    layer = stage.GetRootLayer()
    if dict(layer.customLayerData).get(layout.LAYER_DATA_KEY) is None:
        log.warning("%s: an old-layout asset: no checksums to verify", root)
        return
    integrity.check(layout.version_folder(root, layer), checksums=True)
    log.info("verified the checksums of %s", root)
