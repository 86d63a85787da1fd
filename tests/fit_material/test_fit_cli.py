"""``fit-material fit CAPTURE -o MATERIAL`` (fitter.pipeline): end to end on an ideal
capture, resumable checkpoints, the synthesis hook, clear errors."""
from __future__ import annotations

import shutil
import sys
import types

import numpy as np
import pytest

import fitter.fit_output as fit_output
import fitter.pipeline as pipeline
import fitter.sample_cache as sample_cache
from fit_material.main import main
from capture_util import write_two_camera_capture
from microfacet.analytic import make_ndf
from microfacet.capture import Manifest
from microfacet.grid import DEFAULT_GRID
from microfacet.material import FIT_FLAGS, Material
from microfacet.procedural import tabulate_material
from microfacet.reference import test_manifest, write_reference_capture


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cap")
    mat = tabulate_material("ggx", 0.15, 0.3, rotation_deg=30, eta=1.5, ks=0.2,
                            albedo=(0.4, 0.3, 0.2), texels=(4, 3), pattern="concentric")
    write_reference_capture(folder, test_manifest(texels=(4, 3), lights=(16, 16)), mat)
    return folder, mat


def _run(argv, capsys):
    code = 0
    try:
        main(argv)
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_fit_writes_a_partial_material(capture, tmp_path, capsys):
    folder, truth = capture
    out = tmp_path / "mat"
    code, stdout, _ = _run(["fit", str(folder), "-o", str(out), "--no-synthesis", "--chunk", "5"], capsys)
    assert code == 0, stdout
    mat = Material.load(out)
    assert (mat.width, mat.height) == (4, 3) and mat.n_ndfs == 12
    assert mat.observed is not None and 0.3 < mat.coverage.mean() < 0.95
    np.testing.assert_allclose(mat.coverage.ravel(), mat.observed.reshape(12, -1).mean(1), rtol=1e-6)
    assert mat.provenance["fallback"] and "lobe" in mat.provenance["fallback"]
    assert np.abs(mat.eta - 1.5).max() < 0.05 and np.abs(mat.ks / 0.2 - 1).max() < 0.03
    assert np.abs(mat.albedo - truth.albedo).max() < 0.01
    assert not (tmp_path / ".mat.work").exists()          # removed after success


def test_anchor_stride_is_recorded_and_1_fits_every_texel_in_full(capture, tmp_path, capsys):
    """--anchor-stride: the followers' count in the provenance and the summary; the
    material within the truth's tolerance either way."""
    folder, truth = capture
    followed = {}
    for stride in (2, 1):
        out = tmp_path / f"mat{stride}"
        code, stdout, _ = _run(["fit", str(folder), "-o", str(out), "--no-synthesis", "--chunk", "12",
                                "--anchor-stride", str(stride)], capsys)
        assert code == 0, stdout
        mat = Material.load(out)
        assert mat.provenance["anchors"]["stride"] == stride
        followed[stride] = mat.provenance["anchors"]["followed"]
        assert ("kept their anchor's" in stdout) == (stride > 1)
        assert np.abs(mat.eta - 1.5).max() < 0.05 and np.abs(mat.ks / 0.2 - 1).max() < 0.03
        assert np.abs(mat.albedo - truth.albedo).max() < 0.01
    # anchors at rows and columns 0 and 2 of the 4 × 3 texels: 4, and 8 followers
    assert 0 < followed[2] <= 8 and followed[1] == 0


def test_pool_eta_gives_the_material_one_eta(capture, tmp_path, capsys):
    """--pool-eta: one η for the sample (one material), the η of the texels' misfits
    together, which for an in-model capture is the true η; the default is each texel's
    own (the conservative rule); --eta fixes it and needs no search."""
    folder, _ = capture
    out = tmp_path / "mat"
    code, stdout, _ = _run(["fit", str(folder), "-o", str(out), "--no-synthesis", "--pool-eta"], capsys)
    assert code == 0, stdout
    mat = Material.load(out)
    pooled = mat.provenance["options"]["pooled_eta"]
    assert len(pooled) == 1 and pooled["0"]["texels"] == mat.width * mat.height
    assert np.all(mat.eta == np.float32(pooled["0"]["eta"])) and abs(pooled["0"]["eta"] - 1.5) < 0.05
    assert np.abs(mat.ks / 0.2 - 1).max() < 0.03
    # no flag but parametric (a GGX capture: the texels' own lobes predict as well as tables)
    assert not (mat.fit_flags & ~FIT_FLAGS["parametric"]).any() and mat.fit_residual.max() < 0.05
    code, _, _ = _run(["fit", str(folder), "-o", str(out), "--no-synthesis", "--pool-eta", "--eta", "1.7"], capsys)
    assert code == 0 and np.allclose(Material.load(out).eta, 1.7)
    code, _, _ = _run(["fit", str(folder), "-o", str(out), "--no-synthesis"], capsys)
    per = Material.load(out)
    assert code == 0 and "pooled_eta" not in per.provenance["options"] and np.abs(per.eta - 1.5).max() < 0.1


@pytest.fixture(scope="module")
def two_camera_capture(tmp_path_factory):
    """A GGX material (η = 1.6) in a checker of orientations, from the 45° camera and a
    steep one (15° from the normal, opposite azimuth)."""
    mat = tabulate_material("ggx", 0.2, 0.35, rotation_deg=30, eta=1.6, ks=0.3, albedo=(0.4, 0.3, 0.2),
                            texels=(3, 3), pattern="checker", squares=2)
    return write_two_camera_capture(tmp_path_factory.mktemp("two_cameras"), mat, (3, 3), (12, 12))


def test_with_two_cameras_a_material_shares_the_median_of_its_texels_eta(two_camera_capture, tmp_path, capsys):
    """By default (--eta-pooling median) the refit holds one η for the material: the
    median, in log(η − 1), of the partial fit's per-texel η; without synthesis a second
    pass holds it. The CLI prints it; --per-texel-eta keeps each texel's own."""
    r = pipeline.fit_capture(two_camera_capture, tmp_path / "lib", progress=False)
    pooled = r.stats["pooled_eta"][0]
    own = r.partial.eta.ravel()
    assert np.isclose(pooled["eta"], 1.0 + np.exp(np.median(np.log(own - 1.0))))
    assert np.allclose(r.material.eta, np.float32(pooled["eta"])) and abs(pooled["eta"] - 1.6) < 0.1
    assert r.material.provenance["stages"] == ["partial fit", "synthesis", "refit"]
    # texels whose own joint fit did not determine η say so; a joint texel's was determined
    flags = r.material.fit_flags
    pooled_texels = (flags & FIT_FLAGS["eta_pooled"]) > 0
    assert r.material.provenance["fit_flags"]["eta_pooled"] == pooled_texels.sum() < 9
    assert not (pooled_texels & ((flags & FIT_FLAGS["joint_lobe"]) > 0)).any()
    assert np.all((r.material.ks >= 0) & (r.material.ks <= 1)) and np.abs(r.material.ks / 0.3 - 1).max() < 0.1
    out = tmp_path / "cli"
    code, stdout, _ = _run(["fit", str(two_camera_capture), "-o", str(out), "--no-synthesis"], capsys)
    mat = Material.load(out)
    assert code == 0 and "η of material 0:" in stdout and "fit at the pooled η" in mat.provenance["stages"]
    assert np.ptp(mat.eta) == 0 and "pooled_eta" in mat.provenance["options"]
    code, _, _ = _run(["fit", str(two_camera_capture), "-o", str(out), "--no-synthesis", "--per-texel-eta"], capsys)
    assert code == 0 and "pooled_eta" not in Material.load(out).provenance["options"]


def test_fit_resumes_from_checkpoints(capture, tmp_path, capsys, monkeypatch):
    folder, _ = capture
    out, work = tmp_path / "mat", tmp_path / "work"
    args = ["fit", str(folder), "-o", str(out), "--no-synthesis", "--chunk", "4",
            "--work", str(work), "--keep-work"]
    assert _run(args, capsys)[0] == 0
    assert len(list(work.glob("fit_*.npz"))) == 3
    first = Material.load(out)

    def boom(*a, **k):
        raise AssertionError("samples re-extracted although checkpoints exist")
    monkeypatch.setattr(pipeline, "cached_samples", boom)          # a chunk's samples
    monkeypatch.setattr(sample_cache, "image_radiance", boom)      # an image read for the cache
    assert _run(args, capsys)[0] == 0                     # all chunks from checkpoints
    np.testing.assert_array_equal(Material.load(out).ndf, first.ndf)
    # other options: the checkpoints are stale and must not be reused
    with pytest.raises(AssertionError, match="re-extracted"):
        main(args + ["--iterations", "5"])


def test_a_full_disk_is_a_clear_error_and_the_fit_resumes(capture, tmp_path, capsys, monkeypatch):
    """The disk fills while the second chunk's checkpoint is written: a one-line error
    naming the file, exit status 1, the first checkpoint kept; the same command then
    finishes from it."""
    import errno
    folder, _ = capture
    out, work = tmp_path / "mat", tmp_path / "work"
    args = ["fit", str(folder), "-o", str(out), "--no-synthesis", "--chunk", "4", "--work", str(work)]
    savez, calls = np.savez, []

    def fills(f, **arrays):
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        savez(f, **arrays)
    monkeypatch.setattr(np, "savez", fills)
    code, _, err = _run(args, capsys)
    assert code == 1 and "No space left on device" in err and "run the same command again" in err
    assert str(work / "fit_") in err and "Traceback" not in err
    assert len(list(work.glob("fit_*.npz"))) == 1 and not out.exists()
    monkeypatch.setattr(np, "savez", savez)
    assert _run(args, capsys)[0] == 0
    assert Material.load(out).ndf.shape[0] == 12


@pytest.mark.parametrize("synthesis", [False, True])
def test_the_work_folder_grows_to_what_work_bytes_says(capture, tmp_path, capsys, synthesis):
    """fitter.pipeline.work_bytes, the size the short-of-space warning checks against,
    is what a kept work folder holds (within 5 %: the files' headers), but for synthesis's
    representatives (about one texel in 100, a few at this size)."""
    folder, mat = capture
    work = tmp_path / "work"
    args = ["fit", str(folder), "-o", str(tmp_path / "mat"), "--chunk", "4", "--work", str(work), "--keep-work"]
    assert _run(args + ([] if synthesis else ["--no-synthesis"]), capsys)[0] == 0
    held = sum(f.stat().st_size for f in work.rglob("*") if f.is_file() and f.name != "synthesis_reps.npz")
    want = pipeline.work_bytes(mat.width * mat.height, len(Manifest.load(folder).images), DEFAULT_GRID,
                               2 if synthesis else 1, synthesis)
    assert abs(held / want - 1) < 0.05


def test_a_disk_short_of_the_work_folder_is_warned_about(capture, tmp_path, monkeypatch):
    folder, _ = capture
    monkeypatch.setattr(pipeline.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**6, 10**6, 1000))
    with pytest.warns(UserWarning, match=r"grows to about \d+\.\d MB and its disk has 0.0 MB free"):
        pipeline.fit_capture(folder, tmp_path / "mat", synthesis=False, progress=False, max_iter=2)
    # the command line prints it as it prints its own warnings: one line, no source location
    # (in a process of its own: pytest records this one's warnings instead of printing them)
    import subprocess
    code = ("import shutil, sys; import fitter.pipeline as p; from fit_material.main import main; "
            "p.shutil.disk_usage = lambda _: shutil._ntuple_diskusage(10**6, 10**6, 1000); main(sys.argv[1:])")
    run = subprocess.run([sys.executable, "-c", code, "fit", str(folder), "-o", str(tmp_path / "m2"),
                          "--no-synthesis", "--iterations", "2"], capture_output=True, text=True)
    assert run.returncode == 0
    line = next(x for x in run.stderr.splitlines() if "grows to about" in x)
    assert line.startswith("warning: ") and "UserWarning" not in run.stderr and "warnings.warn" not in run.stderr


def test_checkpoints_of_another_chunk_size_are_not_reused(capture, tmp_path, capsys):
    """Checkpoints are named by texel range: a rerun with another --chunk refits what
    does not match instead of stitching chunks of the wrong size together."""
    folder, _ = capture
    work = tmp_path / "work"
    base = ["fit", str(folder), "--no-synthesis", "--work", str(work), "--keep-work"]
    assert _run(base + ["-o", str(tmp_path / "a"), "--chunk", "4"], capsys)[0] == 0
    assert _run(base + ["-o", str(tmp_path / "b"), "--chunk", "6"], capsys)[0] == 0
    assert len(list(work.glob("fit_*.npz"))) == 3 + 2
    assert _run(["fit", str(folder), "--no-synthesis", "-o", str(tmp_path / "c"), "--chunk", "6"],
                capsys)[0] == 0                                  # fresh
    np.testing.assert_array_equal(Material.load(tmp_path / "b").ndf, Material.load(tmp_path / "c").ndf)


def test_fit_in_worker_processes_is_the_same_fit(capture, tmp_path, capsys):
    """--jobs 2 fits two chunks at once in worker processes, partial fit and refit, and
    gives the same material as one process with the same chunks; an error in a worker (a
    missing image with --strict) is reported as in one process."""
    folder, _ = capture
    one, two = tmp_path / "one", tmp_path / "two"
    assert _run(["fit", str(folder), "-o", str(one), "--chunk", "6"], capsys)[0] == 0
    code, stdout, _ = _run(["fit", str(folder), "-o", str(two), "--chunk", "6", "-j", "2", "--work",
                            str(tmp_path / "work"), "--keep-work"], capsys)
    assert code == 0 and "refit" in stdout
    assert len(list((tmp_path / "work").glob("fit_*.npz"))) == 2
    assert len(list((tmp_path / "work").glob("refit_*.npz"))) == 2
    a, b = Material.load(one), Material.load(two)
    for name in ("ndf", "ks", "eta", "albedo", "observed", "synthesized"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name), err_msg=name)

    broken = tmp_path / "cap"
    shutil.copytree(folder, broken)
    missing = Manifest.load(broken).images[5].file
    (broken / missing).unlink()
    code, _, err = _run(["fit", str(broken), "-o", str(tmp_path / "m"), "--strict", "-j", "2",
                         "--chunk", "6", "--no-synthesis"], capsys)
    assert code == 2 and "error:" in err and missing in err
    assert not (tmp_path / "m").exists()
    code, _, err = _run(["fit", str(folder), "-o", str(tmp_path / "m"), "-j", "0"], capsys)
    assert code == 2 and "--jobs" in err


def test_fit_writes_a_dictionary_of_canonical_ndfs(capture, tmp_path, capsys):
    """--dictionary K: K canonical NDFs with a per-texel index and rotation (docs/method.md §6
    output) instead of one table per texel. The sample is one GGX turned per texel, so two
    atoms hold it: each texel's NDF stays within 1 % of the dense fit's and as close to
    the truth; coverage and the colour maps are the dense fit's."""
    folder, truth = capture
    assert _run(["fit", str(folder), "-o", str(tmp_path / "dense")], capsys)[0] == 0
    code, stdout, _ = _run(["fit", str(folder), "-o", str(tmp_path / "dict"), "--dictionary", "2"], capsys)
    assert code == 0 and "dictionary: 2 canonical NDFs" in stdout
    dense, comp = Material.load(tmp_path / "dense"), Material.load(tmp_path / "dict")
    assert comp.n_ndfs == 2 and comp.observed is None
    assert comp.provenance["dictionary"]["relative_error"] < 0.01
    g = dense.grid

    def ndfs(m):
        return g.normalise(m.texel_ndfs().reshape(-1, *g.shape))

    def rel(x, y):
        return np.sqrt(((x - y) ** 2).sum((1, 2)) / (y ** 2).sum((1, 2)))
    assert rel(ndfs(comp), ndfs(dense)).max() < 0.01
    assert rel(ndfs(comp), ndfs(truth)).max() < 1.2 * rel(ndfs(dense), ndfs(truth)).max() + 0.005
    np.testing.assert_array_equal(comp.coverage, dense.coverage)
    np.testing.assert_array_equal(comp.ks, dense.ks)


def test_the_dictionary_is_the_default_above_the_dense_limit(capture, tmp_path, capsys, monkeypatch):
    """Above fit_output.DENSE_LIMIT texels fit writes DEFAULT_ATOMS canonical NDFs unless
    told --dense (one table per texel) or --dictionary K; at or below it, the dense output.
    The limits are lowered here so that the 4 × 3 capture is "large"."""
    assert fit_output.output_atoms(fit_output.DENSE_LIMIT) == 0
    assert fit_output.output_atoms(fit_output.DENSE_LIMIT + 1) == fit_output.DEFAULT_ATOMS
    assert fit_output.output_atoms(10**6, 0) == 0 and fit_output.output_atoms(4, 7) == 7
    folder, _ = capture
    monkeypatch.setattr(fit_output, "DENSE_LIMIT", 11)
    monkeypatch.setattr(fit_output, "DEFAULT_ATOMS", 2)
    args = ["fit", str(folder), "--no-synthesis", "-o"]
    code, stdout, _ = _run(args + [str(tmp_path / "auto")], capsys)
    assert code == 0 and "dictionary: 2 canonical NDFs" in stdout
    assert Material.load(tmp_path / "auto").n_ndfs == 2
    code, stdout, _ = _run(args + [str(tmp_path / "dense"), "--dense"], capsys)
    assert code == 0 and "canonical NDFs" not in stdout
    dense = Material.load(tmp_path / "dense")
    assert dense.n_ndfs == 12 and dense.observed is not None
    code, _, err = _run(args + [str(tmp_path / "both"), "--dense", "--dictionary", "3"], capsys)
    assert code == 2 and "--dense" in err and not (tmp_path / "both").exists()
    monkeypatch.setattr(fit_output, "DENSE_LIMIT", 12)
    assert _run(args + [str(tmp_path / "small")], capsys)[0] == 0
    assert Material.load(tmp_path / "small").n_ndfs == 12


def test_synthesis_hook_and_refit(capture, tmp_path, capsys, monkeypatch):
    """With a synthesis module, its completed tables are refitted (docs/method.md §5.5) and
    its masks and confidence are stored."""
    folder, truth = capture
    calls = {}

    def synthesize(grid, tables, observed, **kw):
        calls["shape"] = tables.shape
        done = truth.texel_ndfs().reshape(tables.shape)    # a perfect synthesis
        return types.SimpleNamespace(tables=done, synthesized=~observed,
                                     confidence=np.full(len(tables), 0.9), stats={})
    monkeypatch.setitem(sys.modules, "fitter.synthesis", types.SimpleNamespace(synthesize=synthesize))
    out = tmp_path / "mat"
    code, stdout, _ = _run(["fit", str(folder), "-o", str(out)], capsys)
    assert code == 0 and "refit" in stdout
    mat = Material.load(out)
    assert calls["shape"] == (12, 32, 96)
    assert mat.synthesized is not None and np.all(mat.synthesized == ~mat.observed)
    np.testing.assert_allclose(mat.confidence, 0.9)
    assert np.abs(mat.eta - 1.5).max() < 0.05


def test_the_refit_holds_each_texels_eta(capture, tmp_path, monkeypatch):
    """After synthesis the refit redoes the NDF, not η (docs/method.md §5, steps 4-6 and
    not 7): with one camera each texel keeps its partial fit's η exactly, even where the
    completion is far from the truth (a broad GGX: a free η search moves η there)."""
    folder, truth = capture
    broad = DEFAULT_GRID.tabulate(make_ndf("ggx", 0.6))

    def synthesize(grid, tables, observed, **kw):
        done = np.where(observed, tables, np.broadcast_to(broad, tables.shape))
        return types.SimpleNamespace(tables=done, synthesized=~observed,
                                     confidence=np.full(len(tables), 0.5), stats={})
    monkeypatch.setitem(sys.modules, "fitter.synthesis", types.SimpleNamespace(synthesize=synthesize))
    res = pipeline.fit_capture(folder, tmp_path / "mat", chunk=5)
    assert res.material.provenance["stages"] == ["partial fit", "synthesis", "refit"]
    np.testing.assert_array_equal(res.material.eta, res.partial.eta)
    assert np.abs(res.material.eta - 1.5).max() < 0.05


def test_bad_capture_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "cap").mkdir()
    code, _, err = _run(["fit", str(tmp_path / "cap"), "-o", str(tmp_path / "m")], capsys)
    assert code == 2 and "manifest.json" in err and err.startswith("error:")


def test_excluded_images_are_reported(capture, tmp_path, capsys):
    folder = tmp_path / "cap"
    shutil.copytree(capture[0], folder)
    m = Manifest.load(folder)
    for im in m.images[:3]:
        (folder / im.file).unlink()
    (folder / m.images[3].file).write_text("junk")
    code, _, err = _run(["fit", str(folder), "-o", str(tmp_path / "m"), "--no-synthesis"], capsys)
    assert code == 0
    assert "3 missing image(s) excluded" in err and "corrupt image excluded" in err
    code, _, err = _run(["fit", str(folder), "-o", str(tmp_path / "m"), "--strict",
                         "--no-synthesis"], capsys)
    assert code == 2 and "strict" in err


@pytest.mark.parametrize("value", ["x", "0", "5"])
def test_lobes_option_rejects_what_it_cannot_fit(tmp_path, value, capsys):
    """--lobes takes auto or 1-4; anything else is a usage error (exit status 2)."""
    with pytest.raises(SystemExit) as e:
        main(["fit", str(tmp_path), "-o", str(tmp_path / "m"), "--lobes", value])
    assert e.value.code == 2
    assert "expected 'auto' or an integer 1-4" in capsys.readouterr().err


def test_fit_material_keeps_freed_memory_on_glibc(monkeypatch):
    """fitter.heap: on Linux with glibc the heap setting applies (mallopt accepts both
    parameters), and the fit-material entry point sets it before any command runs."""
    import platform

    import fitter.heap as heap

    if not (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"):
        pytest.skip("glibc only")
    assert heap.keep_freed_memory() is True
    calls = []
    monkeypatch.setattr(heap, "keep_freed_memory", lambda: calls.append(1) or True)
    main(["--help"])
    assert calls == [1]
