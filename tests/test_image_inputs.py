"""Image files checked before a run: the solid labels against the image's values, numbers only, finite
voxels, headers against the bytes a file holds, archives measured before they are inflated, TIFF slices
that are not TIFF. Tiny images; every case through ``lbmdem run --plan`` (nothing allocated)."""

import io
import zipfile

import numpy as np
import numpy.lib.format as npy_format
import pytest

from warp_lbmdem.cli import main
from warp_lbmdem.errors import SceneError
from warp_lbmdem.image import image_from_array, image_grey_from_array


def rod(dtype=np.uint8, solid=1, pore=0):
    """A square rod along z in an 8 x 6 x 6 box: percolates (the pore around it) and has both phases."""
    img = np.full((8, 6, 6), pore, dtype=dtype)
    img[:, 2:4, 2:4] = solid
    return img


def scene_for(tmp_path, name, image_keys=""):
    scene = tmp_path / f"{name}.toml"
    scene.write_text(f'[scene]\nkind = "image"\n[image]\nfile = "{name}"\nvoxel_size_m = 1e-5\n{image_keys}'
                     '[domain]\nbuffer_cells = 1\n')
    return scene


def plan(scene, capsys, *extra):
    rc = main(["run", str(scene), "--plan", *extra])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err and "internal error" not in cap.err, cap.err
    return rc, cap.err


def test_a_0_255_image_with_the_default_labels_is_refused_naming_the_labels_and_values(tmp_path, capsys):
    np.save(tmp_path / "seg.npy", rod(solid=255))
    rc, err = plan(scene_for(tmp_path, "seg.npy"), capsys)
    assert rc == 2
    assert "image.solid_labels = [1]" in err and "(0, 255)" in err and "image.solid_labels = [255]" in err
    assert "seg.npy" in err
    # with the labels it names, the same image plans
    rc, _ = plan(scene_for(tmp_path, "seg.npy", "solid_labels = [255]\n"), capsys)
    assert rc == 0


@pytest.mark.parametrize("make, match", [
    (lambda: np.zeros((8, 6, 6), np.uint8), r"no solid voxel.*\(0\).*empty box"),
    (lambda: np.where(rod() == 1, "a", "b"), r"holds text"),
    (lambda: rod(np.float32, 0.9995, 0.0005), r"not whole labels.*image\.grey = true"),
    (lambda: rod().astype(np.complex64), r"complex numbers"),
])
def test_images_without_solid_or_of_other_values_are_refused(tmp_path, capsys, make, match):
    np.save(tmp_path / "img.npy", make())
    rc, err = plan(scene_for(tmp_path, "img.npy"), capsys)
    assert rc == 2
    import re

    assert re.search(match, err), err


def test_a_float_image_of_whole_labels_is_read_as_labels():
    img = image_from_array(rod(np.float32, 1.0, 0.0), 1e-5)
    assert img.solid.sum() == 8 * 4
    with pytest.raises(SceneError, match="no pore voxel"):  # (every voxel solid: refused as before)
        image_from_array(np.ones((4, 4, 4), np.uint8), 1e-5)


@pytest.mark.parametrize("grey", [False, True])
def test_a_nan_voxel_is_refused_naming_the_file(tmp_path, capsys, grey):
    img = rod(np.float32, 1.0, 0.0)
    img[3, 0, 1] = np.nan
    np.save(tmp_path / "nan.npy", img)
    keys = "grey = true\ngrey_range = [0.0, 1.0]\n" if grey else ""
    rc, err = plan(scene_for(tmp_path, "nan.npy", keys), capsys)
    assert rc == 2 and "nan.npy" in err and "not a finite number" in err and "[3, 0, 1]" in err


def test_a_grey_image_without_solid_is_refused():
    with pytest.raises(SceneError, match="no solid.*grey value"):
        image_grey_from_array(np.zeros((4, 4, 4), np.float32), 1e-5, (0.0, 1.0), source="g.npy")
    assert image_grey_from_array(rod(np.float32, 0.5, 0.0), 1e-5, (0.0, 1.0)).porosity == pytest.approx(
        1 - 0.5 * 4 / 36)


def _npy_header_only(shape, dtype="|u1"):
    buf = io.BytesIO()
    npy_format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_an_npy_header_claiming_more_than_the_file_holds_is_refused_before_allocation(tmp_path, capsys, monkeypatch):
    (tmp_path / "huge.npy").write_bytes(_npy_header_only((100000, 100000, 100000)) + b"\0" * 100)
    calls = []
    real = np.load
    monkeypatch.setattr(np, "load", lambda *a, **k: calls.append(a) or real(*a, **k))
    rc, err = plan(scene_for(tmp_path, "huge.npy"), capsys)
    assert rc == 2 and "huge.npy" in err and "claims" in err and "100 bytes" in err
    assert calls == []  # refused from the header: nothing loaded


def test_an_npz_member_whose_header_lies_is_refused(tmp_path, capsys):
    with zipfile.ZipFile(tmp_path / "lie.npz", "w") as zf:
        zf.writestr("image.npy", _npy_header_only((1000, 1000, 1000)) + b"\0" * 64)
    rc, err = plan(scene_for(tmp_path, "lie.npz"), capsys)
    assert rc == 2 and "lie.npz" in err and "'image'" in err and "claims" in err


def test_an_npz_image_bomb_is_refused_before_it_is_inflated(tmp_path, capsys, monkeypatch):
    """A member that deflates more than numeric data can (zeros: ~1000 times) is refused from the zip
    directory (the floor lowered so that the archive stays small)."""
    from warp_lbmdem import files

    monkeypatch.setattr(files, "INFLATION_FLOOR", 2**20)
    img = np.zeros((64, 64, 512), np.uint8)
    img[:, 10:12, 10:12] = 1
    np.savez_compressed(tmp_path / "bomb.npz", image=img)
    rc, err = plan(scene_for(tmp_path, "bomb.npz"), capsys)
    assert rc == 2 and "bomb.npz" in err and "inflates" in err and "before it is inflated" in err


def test_an_image_larger_than_the_memory_limit_is_refused_from_its_header(tmp_path, capsys):
    shape = (64, 64, 64)
    np.lib.format.open_memmap(tmp_path / "big.npy", mode="w+", dtype=np.uint8, shape=shape).flush()
    rc, err = plan(scene_for(tmp_path, "big.npy"), capsys, "--memory-limit-gb", "0.0001")
    assert rc == 2 and "reading image.file" in err and "262,144 voxels" in err


def test_fake_tiff_slices_exit_2(tmp_path, capsys):
    pytest.importorskip("tifffile")
    folder = tmp_path / "slices"
    folder.mkdir()
    for i in range(3):
        (folder / f"slice_{i}.tif").write_bytes(b"this is not a TIFF file" * 4)
    rc, err = plan(scene_for(tmp_path, "slices"), capsys)
    assert rc == 2 and "slice_0.tif" in err and "not a readable TIFF" in err


def test_a_device_as_a_raw_image_is_refused(tmp_path, capsys):
    scene = tmp_path / "raw.toml"
    scene.write_text('[scene]\nkind = "image"\n[image]\nfile = "/dev/zero"\nformat = "raw"\nshape = [4, 4, 4]\n'
                     'voxel_size_m = 1e-5\n')
    rc, err = plan(scene, capsys)
    assert rc == 2 and "/dev/zero" in err and "a device" in err


def _fuzz_image(rng):
    """A small image of a random kind: labels of a random dtype and value set, floats with NaN or
    fractions, text, a single value, or a valid rod."""
    kind = rng.integers(7)
    img = rod()
    if kind == 0:
        return img * int(rng.choice([1, 2, 255]))
    if kind == 1:
        return img.astype(rng.choice([np.uint16, np.int32, np.float64, bool]))
    if kind == 2:
        f = img.astype(np.float32) * rng.uniform(0.1, 2.0)
        f[tuple(rng.integers(0, 6, 3))] = rng.choice([np.nan, np.inf, 0.5])
        return f
    if kind == 3:
        return np.full((6, 6, 6), rng.integers(0, 3), np.uint8)
    if kind == 4:
        return np.where(img == 1, "s", "p")
    if kind == 5:
        return rng.integers(0, 3, (6, 5, 4)).astype(np.uint8)
    return img[: rng.integers(1, 9)]


@pytest.mark.parametrize("i", range(24))
def test_fuzzed_images_plan_or_exit_2(i, tmp_path, capsys):
    rng = np.random.default_rng(1000 + i)
    np.save(tmp_path / "f.npy", _fuzz_image(rng))
    labels = rng.choice(["", "solid_labels = [1]\n", "solid_labels = [255]\n", "solid_labels = [1, 2]\n"])
    rc, err = plan(scene_for(tmp_path, "f.npy", labels), capsys)
    assert rc in (0, 2), err
    if rc == 2:
        assert err.startswith("lbmdem: error: ") and err.count("\n") == 1, err
