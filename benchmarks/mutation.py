"""Mutation run: plausible one-line bugs in the code the tests must guard, each applied alone to a
temporary copy of the project, and the tests of its class run against it.  A mutant is *killed* when
those tests fail (or time out), *survived* when they pass.

    .venv/bin/python benchmarks/mutation.py                  # every mutant, ~10 min on 2 cores
    .venv/bin/python benchmarks/mutation.py -j 2             # two copies in parallel
    .venv/bin/python benchmarks/mutation.py --class alpha    # one class
    .venv/bin/python benchmarks/mutation.py --only S1 P1     # named mutants
    .venv/bin/python benchmarks/mutation.py --list           # the mutants, nothing run
    .venv/bin/python benchmarks/mutation.py --check          # each snippet occurs once in today's code

The project itself is never modified: the run copies the source folders and the tests into a
temporary folder (deleted at the end), points ``import instlod`` at the copy (a package of symlinks
on ``PYTHONPATH``, found before the editable install), writes no bytecode (a mutant and its restore
can fall within one second, which would let a stale ``.pyc`` be used), and restores each mutated
file from memory before the next mutant.  Before the mutants, every class's tests are run once on the
unmutated copy and must pass.  Exit status 0 when every mutant was killed, 1 otherwise.

A mutant is ``Mutant(id, class, file, original, replacement, what[, tests])``: ``original`` must occur
exactly once in ``file``.  Classes and the tests they run are in :data:`CLASS_TESTS` (``tests`` adds
pytest node ids for one mutant).
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Folders copied into the temporary project (the packages, the tests and what they read).  ``instlod/``
#: goes into the shim instead: in the project folder (the tests' working directory, first on
#: ``sys.path``) it would be found first and its subpackages then resolved by the editable install.
COPY = ("runtime", "bake", "cli", "harness", "tests", "assets", "docs")
#: The package map of pyproject.toml: import name -> folder.
PACKAGES = {"runtime": "runtime", "bake": "bake", "cli": "cli", "harness": "harness"}


@dataclass(frozen=True)
class Mutant:
    id: str
    cls: str
    file: str
    original: str
    replacement: str
    what: str
    tests: tuple = ()  # extra tests for this mutant (pytest node ids), besides its class's


def tests_of(m: Mutant) -> list[str]:
    return CLASS_TESTS[m.cls] + list(m.tests)


CLASS_TESTS = {
    "selection": ["tests/test_lod_rules.py", "tests/test_lod_selection.py"],
    "pack": ["tests/test_pack_bounds.py", "tests/test_pack.py", "tests/test_pack_untrusted.py",
             "tests/test_golden.py"],
    "error": ["tests/test_error_measure.py"],
    "alpha": ["tests/test_alpha_rule.py", "tests/test_trace_alpha.py"],
    "cache": ["tests/test_cache_key.py"],
    "camera": ["tests/test_camera.py"],
    "plan": ["tests/test_plan.py", "tests/test_plan_runtime.py"],
    "calibrate": ["tests/test_calibrate.py", "tests/test_native.py"],
    "native": ["tests/test_native.py"],
}

M = Mutant
LOD, CAM, PACK, IMP = "runtime/lod.py", "runtime/camera.py", "runtime/pack.py", "runtime/imposter.py"
PACK_CHECKS = "runtime/pack_checks.py"  # the manifest checks (split out of pack.py)
PLAN = "runtime/plan.py"
DEC, PIPE, MAT, CACHE = "bake/decimate.py", "bake/pipeline.py", "runtime/materials.py", "bake/cache.py"
SRC = "bake/sources.py"

MUTANTS = [
    # --- level selection (runtime/lod.py) --------------------------------------------------------
    M("S1", "selection", LOD, "lo = np.where(b > 0, offset + to_x(b * (1 + h)), -np.inf)",
      "lo = np.where(b > 0, offset + to_x(b * (1 - h)), -np.inf)", "wrong hysteresis sign: lower band edge"),
    M("S2", "selection", LOD, "hi = np.where(b > 0, offset + to_x(b * (1 - h)), -np.inf)",
      "hi = np.where(b > 0, offset + to_x(b * (1 + h)), -np.inf)",
      "wrong hysteresis sign: upper band edge"),
    M("S3", "selection", LOD, "imposter = (b_imp, b_imp * (1 - h), b_imp * (1 + h))",
      "imposter = (b_imp, b_imp * (1 + h), b_imp * (1 + h))", "wrong hysteresis sign: staying an imposter"),
    M("S4", "selection", LOD, "imposter = (b_imp, b_imp * (1 - h), b_imp * (1 + h))",
      "imposter = (b_imp, b_imp * (1 - h), b_imp * (1 - h))", "wrong hysteresis sign: becoming an imposter"),
    M("S5", "selection", LOD, "            imp = x > fresh\n", "            imp = x >= fresh\n",
      "< vs <=: imposter at exactly imposter_px"),
    M("S6", "selection", LOD, "        out += metric >= b\n", "        out += metric > b\n",
      "< vs <=: a level at exactly error_px"),
    M("S7", "selection", LOD, "return np.minimum.accumulate(e[::-1])[::-1]", "return e",
      "non-monotone errors: no suffix minimum"),
    M("S8", "selection", LOD, "return np.minimum.accumulate(e[::-1])[::-1]",
      "return np.maximum.accumulate(e[::-1])[::-1]", "non-monotone errors: suffix maximum"),
    M("S9", "selection", LOD, "        offset = pack.radius\n", "        offset = 0.0\n",
      "error seen from the sphere centre, not its nearest point"),
    M("S10", "selection", LOD, "return float(height_px) / (2.0 * math.tan(math.radians(fov_y_deg) / 2.0))",
      "return float(height_px) / math.tan(math.radians(fov_y_deg) / 2.0)", "wrong focal length: factor 2"),
    M("S11", "selection", LOD, "return float(height_px) / (2.0 * math.tan(math.radians(fov_y_deg) / 2.0))",
      "return float(height_px) / (2.0 * math.tan(math.radians(fov_y_deg)))", "wrong focal length: full fov"),
    M("S12", "selection", LOD, "known = (cur >= 0) & (cur <= n_levels)", "known = (cur >= 0) & (cur < n_levels)",
      "leaving the imposter ignores the mesh bands (the bug fixed in this branch)"),
    M("S13", "selection", LOD, "known = (cur >= 0) & (cur <= n_levels)", "known = (cur > 0) & (cur <= n_levels)",
      "off by one: LOD0 instances get no hysteresis"),
    M("S14", "selection", LOD, "lo, hi = raw * (1 + h), raw * (1 - h)", "lo, hi = raw * (1 - h), raw * (1 - h)",
      "wrong hysteresis sign in distance mode"),
    M("S15", "selection", LOD, "settings.distances, dtype=np.float64)[:max(L - 1, 0)]",
      "settings.distances, dtype=np.float64)[:max(L, 0)]", "off by one: distance levels past the last"),
    M("S16", "selection", LOD, "if view.orthographic else d * inv_s\n    inv_s", "if view.orthographic else d\n    inv_s",
      "instance scale ignored"),
    M("S17", "selection", LOD, "c = 2.0 * view.half_height / view.height_px", "c = view.half_height / view.height_px",
      "orthographic pixel size off by 2"),
    M("S18", "selection", LOD, "b_imp = to_x(2.0 * pack.radius / settings.imposter_px)",
      "b_imp = to_x(pack.radius / settings.imposter_px)", "imposter by radius, not diameter"),
    M("S19", "selection", LOD, "e = np.asarray(errors, dtype=np.float64)[1:] / float(error_px)",
      "e = np.asarray(errors, dtype=np.float64)[1:] * float(error_px)", "error budget applied inversely"),
    M("S20", "selection", LOD, "raw = np.where(b > 0, offset + to_x(b), -np.inf)", "raw = offset + to_x(b)",
      "a zero-error level not always allowed"),
    M("S21", "selection", LOD, "imp = np.where(cur == L, x > leave,",
      "imp = np.where(cur == L - 1, x > leave,", "off by one: which level is the imposter"),
    M("S22", "selection", LOD, "hi = count_at_or_above(metric, b * (1.0 - hysteresis))",
      "hi = count_at_or_above(metric, b * (1.0 + hysteresis))", "hysteresis_levels: wrong sign"),
    M("S23", "selection", LOD, 'np.asarray(distance, dtype=np.float64), side="right")',
      'np.asarray(distance, dtype=np.float64), side="left")', "distance_levels: d < t vs d <= t"),
    M("S24", "selection", LOD, "inv_s = 1.0 / np.asarray(scale, dtype=d.dtype)", "inv_s = np.asarray(scale, dtype=d.dtype)",
      "per-instance scales not inverted"),
    M("S25", "selection", LOD, "if pack.has_imposter and settings.imposter_px > 0 and pack.radius > 0:",
      "if settings.imposter_px > 0 and pack.radius > 0:", "imposters for a pack without one"),
    M("S26", "selection", LOD, "to_x = lambda m: m / c  # noqa: E731", "to_x = lambda m: m * c  # noqa: E731",
      "orthographic pixel size inverted"),
    M("S27", "selection", "runtime/scene.py", "cam = (camera.position - self._origin).astype(np.float32)",
      "cam = camera.position.astype(np.float32)", "scene: camera not rebased to the scene origin"),
    M("S28", "selection", "runtime/scene.py", "= sphere_centres(rel, rot, s, g.pack.center).T", "= rel.T",
      "scene: distance to the object origin, not the sphere centre"),
    M("S29", "selection", LOD, "e = np.asarray(errors, dtype=np.float64)[1:] / float(error_px)",
      "e = np.asarray(errors, dtype=np.float64)[:-1] / float(error_px)", "off by one: each level gets the finer one's error"),
    M("S30", "selection", LOD, "known = (cur >= 0) & (cur <= b.size)", "known = (cur >= 0) & (cur < b.size)",
      "hysteresis_levels: the last level without hysteresis"),
    M("S31", "selection", LOD, "m = distance if rule.on_distance else x", "m = x",
      "distance mode divided by the scale"),
    M("S32", "selection", LOD, "                out[:, i, j] = sign * d\n", "                out[:, i, j] = d\n",
      "yaw-and-up rotations: a constant element of a negated column of U kept positive"),
    M("S33", "selection", LOD, "out[:, i, j] = (c * a + s * b + d) * sign", "out[:, i, j] = (c * a - s * b + d) * sign",
      "yaw-and-up rotations: the yaw turned clockwise"),

    # --- the pack reader (runtime/pack.py, runtime/imposter.py) -----------------------------------
    M("P1", "pack", PACK_CHECKS, 'and 0 <= g["material"] < len(mats),', 'and 0 <= g["material"] <= len(mats),',
      "off by one: a material index equal to the number of materials"),
    M("P2", "pack", PACK_CHECKS, 'and 0 <= g["material"] < len(mats),', 'and -1 <= g["material"] < len(mats),',
      "off by one: material index -1"),
    M("P3", "pack", PACK, "if idx.size and int(idx.max()) >= pos.shape[0]:",
      "if idx.size and int(idx.max()) > pos.shape[0]:", "off by one: a vertex index equal to the count"),
    M("P4", "pack", PACK_CHECKS, "isinstance(levels, list) and 1 <= len(levels) <= MAX_LEVELS",
      "isinstance(levels, list) and 1 <= len(levels) <= MAX_LEVELS + 1", "off by one: 65 levels"),
    M("P5", "pack", PACK_CHECKS, "isinstance(levels, list) and 1 <= len(levels) <= MAX_LEVELS",
      "isinstance(levels, list) and 1 <= len(levels) < MAX_LEVELS", "off by one: 64 levels refused"),
    M("P6", "pack", PACK, "or len(shape) > 4", "or len(shape) > 5", "off by one: 5-dimensional blobs"),
    M("P7", "pack", PACK, "if data_start + offset + nbytes > file_size:", "if data_start + offset + nbytes >= file_size:",
      "< vs <=: a blob ending at the end of the file"),
    M("P8", "pack", PACK, "if data_start + offset + nbytes > file_size:", "if data_start + offset > file_size:",
      "a blob's length ignored in the extent check"),
    M("P9", "pack", PACK_CHECKS, 'need(e["triangles"] <= levels[i - 1]["triangles"]',
      'need(e["triangles"] < levels[i - 1]["triangles"]', "< vs <=: a level keeping the previous count"),
    M("P10", "pack", PACK_CHECKS, 'need(expect == e["triangles"]', 'need(expect <= e["triangles"]',
      "groups covering too few triangles"),
    M("P11", "pack", PACK_CHECKS, 'and g["first"] == expect and', 'and g["first"] <= expect and',
      "overlapping groups"),
    M("P12", "pack", PACK_CHECKS, 'need(type(e.get("index")) is int and e["index"] == i',
      'need(type(e.get("index")) is int and e["index"] >= i', "a level with a wrong index"),
    # Texture shapes are checked when the pack is opened, from the blob table (the arrays read later
    # have exactly those shapes, so the same check on first use can no longer fail): the bug there.
    M("P13", "pack", PACK_CHECKS, 't["shape"][2] == 4\n                 and t["shape"][0] >= 1 and t["shape"][1] >= 1,',
      't["shape"][2] == 4,', "empty textures accepted (the bug fixed in this branch)"),
    M("P14", "pack", PACK, "                if not r.finite_by_construction(name) and not np.isfinite(a).all():  # texture lookups index with them\n",
      "                if False:\n", "non-finite UVs accepted (the bug fixed in this branch)"),
    M("P15", "pack", PACK, 'if hashlib.sha256(data).hexdigest() != meta["sha256"]:', "if False:",
      "blob checksums not verified"),
    M("P16", "pack", PACK, "if major > FORMAT_VERSION[0]:", "if major > FORMAT_VERSION[0] + 1:",
      "a newer major version read"),
    M("P17", "pack", PACK, 'r.check_declared(arrays["positions"], (self.vertices, 3),',
      'r.check_declared(arrays["positions"], (self.triangles, 3),', "positions checked against the triangle count"),
    M("P18", "pack", IMP, "and all(type(x) is int and 0 <= x <= tile for x in b)",
      "and all(type(x) is int and 0 <= x <= tile + 1 for x in b)", "off by one: alpha box past the tile"),
    M("P19", "pack", IMP, "and all(type(x) is int and 0 <= x <= tile for x in b)",
      "and all(type(x) is int and -1 <= x <= tile for x in b)", "off by one: alpha box at -1"),
    M("P20", "pack", IMP, "if not 0 <= k < self.n_views:", "if not 0 <= k <= self.n_views:",
      "off by one: view index equal to the count"),
    M("P21", "pack", IMP, "(np.abs(elev) < 89.0).all()", "(np.abs(elev) <= 89.0).all()",
      "< vs <=: elevation 89"),
    M("P22", "pack", IMP, "version > IMPOSTER_VERSION or version < 1", "version > IMPOSTER_VERSION + 1 or version < 1",
      "a newer imposter entry read"),
    M("P23", "pack", PACK, "if len(data) != size:", "if len(data) < size - 1:", "a truncated blob read"),
    M("P24", "pack", PACK, "if count * np.dtype(dtype).itemsize != raw_nbytes:", "if False:",
      "shape and byte count not compared"),
    M("P25", "pack", PACK, "if d.unconsumed_tail or not d.eof:", "if False:", "a zlib blob longer than declared"),
    M("P41", "pack", PACK, "if len(todo) == 1 or span > sum(", "if True or span > sum(",
      "a level's arrays read one by one", ("tests/test_pack_meshopt.py",)),
    M("P42", "pack", PACK, "cut = next((n for n in names if", "cut = next((n for n in names[:1] if",
      "a short read of a level names the wrong blob"),
    M("P43", "pack", "runtime/codec.py", "    if rc == 2:\n        raise fail(", "    if rc == 22:\n        raise fail(",
      "the compiled decoder's padding check ignored", ("tests/test_pack_meshopt.py",)),
    M("P31", "pack", PACK, "if type(v) is not int or v < 0:", "if type(v) is not int or v < -1:",
      "off by one: offset or size -1"),
    M("P32", "pack", PACK, "if mlen > MAX_MANIFEST_BYTES or HEADER.size + mlen > size:", "if HEADER.size + mlen > size:",
      "no manifest size limit"),
    M("P26", "pack", PACK_CHECKS, 'b["radius"] >= 0, "bounds.radius', 'b["radius"] > 0, "bounds.radius',
      "< vs <=: radius 0 refused"),
    M("P27", "pack", PACK_CHECKS, 'need(mat["alpha_mode"] in ("OPAQUE", "MASK", "BLEND"),',
      'need(mat["alpha_mode"] in ("OPAQUE", "BLEND"),', "MASK materials refused"),
    M("P28", "pack", PACK, 'for key, width in (("normals", 3), ("uvs", 2)):', 'for key, width in (("normals", 3),):',
      "UVs not checked"),
    M("P29", "pack", IMP, "1 <= len(ev) <= 16 and 1 <= len(av) <= 64", "1 <= len(ev) <= 16 and 1 <= len(av) < 64",
      "off by one: 64 azimuths refused"),
    M("P30", "pack", IMP, "1 <= len(ev) <= 16 and 1 <= len(av) <= 64", "1 <= len(ev) <= 17 and 1 <= len(av) <= 64",
      "off by one: 17 elevations read"),

    # --- the measured error (bake/decimate.py, bake/pipeline.py) ---------------------------------
    M("E1", "error", DEC, "surface_samples(p1, f1, self.samples), 0, self.maxdist)",
      "surface_samples(p1, f1, self.samples), target, self.maxdist)",
      "swapped direction: the level's samples measured against the level"),
    M("E2", "error", DEC, "d01 = _distances(ms, ml, self.lod0_samples, target, self.maxdist)",
      "d01 = _distances(ms, ml, self.lod0_samples, 0, self.maxdist)",
      "swapped direction: LOD0's samples measured against LOD0"),
    M("E3", "error", DEC, "d = np.concatenate([d01, d10])", "d = d10", "one direction only (level -> LOD0)"),
    M("E4", "error", DEC, "d = np.concatenate([d01, d10])", "d = d01", "one direction only (LOD0 -> level)"),
    M("E5", "error", DEC, "rms=float(np.sqrt(np.mean(d * d)))", "rms=float(np.mean(d))", "rms is a mean"),
    M("E6", "error", DEC, "samples=int(len(d)))", "samples=int(len(d01)))", "sample count of one side"),
    M("E7", "error", DEC, "pts = np.concatenate([positions, pts])", "pts = pts", "vertices not sampled"),
    M("E8", "error", DEC, "tri = rng.choice(len(faces), size=n_face, p=area / total)",
      "tri = rng.choice(len(faces), size=n_face)", "samples not spread by area"),
    M("E9", "error", DEC, "u[flip], v[flip] = 1 - u[flip], 1 - v[flip]", "u[flip], v[flip] = u[flip], v[flip]",
      "samples off the triangles"),
    M("E10", "error", DEC, "self.maxdist = 4.0 * (", "self.maxdist = 0.25 * (", "distances clipped short"),
    M("E11", "error", "bake/packing.py", '"error_max": lv.error.max, "error_rms": lv.error.rms,\n',
      '"error_max": lv.error.rms, "error_rms": lv.error.max,\n', "stored max and rms swapped"),
    M("E12", "error", "bake/packing.py", '"error_samples": lv.error.samples,', '"error_samples": lv.error.samples // 2,',
      "stored sample count per side"),
    M("E13", "error", PIPE, "        if err.max > limit:\n", "        if err.max >= limit:\n",
      "< vs <=: error_max_rel at exactly the limit"),
    M("E14", "error", PIPE, "        if err.max > limit:\n", "        if err.rms > limit:\n",
      "error_max_rel compared with the rms"),
    M("E15", "error", PIPE, "else settings.error_max_rel * radius\n", "else settings.error_max_rel\n",
      "error_max_rel not relative to the radius"),
    M("E16", "error", PIPE, "if cand[1].max < PLAIN_ADVANTAGE * err.max:", "if cand[1].max <= PLAIN_ADVANTAGE * err.max:",
      "< vs <=: the textured variant choice"),
    M("E17", "error", PIPE, "candidates.append((reduced, ref.measure(reduced), rebake))",
      "candidates.append((reduced, ref.measure(groups), rebake))", "LOD0 measured instead of the level"),
    M("E18", "error", DEC, "self.lod0_samples = surface_samples(p0, f0, self.samples)",
      "self.lod0_samples = surface_samples(p0, f0, self.samples // 2)", "fewer samples on LOD0"),
    M("E19", "error", DEC, "faces = np.concatenate([g.faces + o for g, o in zip(groups, offs[:-1])])",
      "faces = np.concatenate([g.faces for g, o in zip(groups, offs[:-1])])", "groups merged without index offsets"),
    M("E21", "error", DEC, "return LevelError(max=float(d.max())", "return LevelError(max=float(np.percentile(d, 99.9))",
      "a robust max instead of the max"),
    M("E20", "error", PIPE, "    err = ref.measure(hull)\n", "    err = ref.measure(groups)\n",
      "the hull level measured as LOD0",
      ("tests/test_appearance.py::test_hull_level_is_added_measured_and_coloured",)),

    # --- the alpha rule (runtime/materials.py) ----------------------------------------------------
    M("A1", "alpha", MAT, "keep[mask] = np.asarray(alpha)[mask] >= np.asarray(cutoff)[mask]",
      "keep[mask] = np.asarray(alpha)[mask] > np.asarray(cutoff)[mask]", "MASK >= -> >"),
    M("A2", "alpha", MAT, "keep[mask] = np.asarray(alpha)[mask] >= np.asarray(cutoff)[mask]",
      "keep[mask] = np.asarray(alpha)[mask] >= np.asarray(cutoff)[mask] - np.float32(1e-6)",
      "MASK with a tolerance"),
    M("A3", "alpha", MAT, "keep[blend] = u < np.asarray(alpha)[blend]", "keep[blend] = u <= np.asarray(alpha)[blend]",
      "BLEND < -> <="),
    M("A4", "alpha", MAT, "u = hash_uniform(np.asarray(seeds)[blend], np.asarray(instance)[blend], np.asarray(prim)[blend])",
      "u = hash_uniform(np.asarray(instance)[blend], np.asarray(seeds)[blend], np.asarray(prim)[blend])",
      "hash keys swapped"),
    M("A5", "alpha", MAT, "u = hash_uniform(np.asarray(seeds)[blend], np.asarray(instance)[blend], np.asarray(prim)[blend])",
      "u = hash_uniform(np.asarray(seeds)[blend], np.asarray(prim)[blend])", "instance left out of the hash"),
    M("A6", "alpha", MAT, "np.full(k, CARD_KEY, np.int64))", "np.zeros(k, np.int64))", "cards without the card key"),
    M("A7", "alpha", MAT, "return accept(np.full(k, 2, np.int8), alpha,", "return accept(np.full(k, 1, np.int8), alpha,",
      "cards as MASK (cutoff 0)"),
    M("A8", "alpha", MAT, "self.alpha_test = (self.mode != 0) & (self.textured | (self.factor[:, 3] < 1.0))",
      "self.alpha_test = (self.mode != 0) & self.textured", "untextured BLEND/MASK never tested"),
    M("A9", "alpha", MAT, "row = np.minimum(((1.0 - vv) * h).astype(np.int64), h - 1)",
      "row = np.minimum((vv * h).astype(np.int64), h - 1)", "texture rows flipped (UV origin)"),
    M("A10", "alpha", MAT, "            out[sel, 3] *= a\n", "            out[sel, 3] = a\n",
      "factor alpha not multiplied in"),
    M("A11", "alpha", MAT, "inside = (col >= 0) & (col < t) & (row >= 0) & (row < t)",
      "inside = (col >= 0) & (col <= t) & (row >= 0) & (row <= t)", "off by one: card texels past the tile"),
    M("A12", "alpha", MAT, "row = np.floor((1.0 - y) * t / 2.0).astype(np.int64)",
      "row = np.floor((1.0 + y) * t / 2.0).astype(np.int64)", "card rows flipped"),
    M("A13", "alpha", MAT, "np.asarray(instance)[sel], np.asarray(tri)[sel])",
      "np.asarray(instance)[sel], np.zeros_like(np.asarray(tri)[sel]))", "triangle left out of the hash"),
    M("A14", "alpha", "runtime/traverse.py", "inst = g.first + cg.members[member]", "inst = cg.members[member]",
      "instance id within the group, not global"),
    M("A15", "alpha", MAT, "a = t[:, 3].astype(np.float32) / 255.0", "a = t[:, 3].astype(np.float32) / 256.0",
      "texel alpha scaled by 1/256"),
    M("A16", "alpha", MAT, "    mask = mode == 1\n", "    mask = mode != 2\n", "OPAQUE tested like MASK"),
    M("A17", "alpha", MAT, "alpha = look.texel(mat[sel], uv)[:, 3]", "alpha = look.texel(mat[sel], uv)[:, 0]",
      "alpha read from the red channel"),
    M("A18", "alpha", MAT, "u[:, None] * uvs[corner[:, 1]] + v[:, None] * uvs[corner[:, 2]]",
      "v[:, None] * uvs[corner[:, 1]] + u[:, None] * uvs[corner[:, 2]]", "barycentrics swapped in the UV lookup"),
    M("A19", "alpha", MAT, "uu = uv[sel, 0] - np.floor(uv[sel, 0])", "uu = uv[sel, 0]", "no repeat wrapping"),
    M("A20", "alpha", MAT, "keep[sel] = accept(look.mode[mat[sel]], alpha, look.cutoff[mat[sel]],",
      "keep[sel] = accept(look.mode[mat[sel]], alpha, look.cutoff[np.zeros_like(mat[sel])],",
      "every triangle takes material 0's cutoff"),
    M("A21", "alpha", "runtime/hashes.py", "            h = h ^ (h >> np.uint64(31))\n",
      "            h = h ^ (h >> np.uint64(30))\n", "the coverage hash changed (tracers disagree)"),
    M("A22", "alpha", MAT, "x = np.where(first, x0 + (x1 - x0) * (u + v), x0 + (x1 - x0) * u)",
      "x = np.where(first, x1 - (x1 - x0) * (u + v), x1 - (x1 - x0) * u)", "card texels mirrored"),

    # --- the cache key (bake/cache.py, BakeSettings.to_json) --------------------------------------
    M("K1", "cache", CACHE, '"toolchain": libs, "settings": sj,', '"toolchain": libs,', "settings left out"),
    M("K2", "cache", CACHE, '"instlod": version, "toolchain": libs,', '"instlod": version,', "toolchain left out"),
    M("K3", "cache", CACHE, 'body = {"cache_format": CACHE_FORMAT, "instlod": version,', 'body = {"cache_format": CACHE_FORMAT,',
      "instlod version left out"),
    M("K4", "cache", CACHE, '"files": [list(f) for f in files]}', '"files": [f[1] for f in files]}',
      "file names left out"),
    M("K5", "cache", CACHE, "        digest = sources.hash_file(path, budget, owner=src, what=what)\n",
      "        digest = str(os.stat(path).st_size)\n", "files keyed by size, not content"),
    M("K6", "cache", CACHE, "        out[_relative(dep, src)] = dep\n", "        pass\n", "dependencies left out"),
    M("K7", "cache", CACHE, '            files.append((rel, "missing"))\n', "            pass\n",
      "missing dependencies left out"),
    # The loader reads an MTL's map_Kd only, so no other map is keyed (the alpha map this mutant left out
    # before is no longer read at all): the same bug on the one map that is.
    M("K8", "cache", SRC, 'elif words[0].lower() == "map_kd" and len(words) > 1:',
      'elif words[0] == "map_kd" and len(words) > 1:', "an MTL's colour map left out (map_Kd matched case-sensitively)"),
    M("K9", "cache", SRC, 'for key, kind in (("buffers", "buffer"), ("images", "image")):',
      'for key, kind in (("buffers", "buffer"),):', "glTF images left out"),
    M("K10", "cache", CACHE, 'body = {"cache_format": CACHE_FORMAT, ', 'body = {', "cache format left out"),
    M("K19", "cache", CACHE, "        return dep.resolve().relative_to(src.resolve().parent).as_posix()\n",
      "        return dep.name\n", "dependency names without their folder"),
    M("K20", "cache", "runtime/pack_write.py", "return json.dumps(obj, sort_keys=True,", "return json.dumps(obj, sort_keys=False,",
      "canonical JSON not sorted"),
    M("K21", "cache", CACHE, '    if rec["key"] != key.key:\n', "    if False:\n", "a record of another key is a hit"),
    M("K22", "cache", CACHE, 'TOOLCHAIN = ("numpy", "pymeshlab", "trimesh",', 'TOOLCHAIN = ("numpy", "trimesh",',
      "pymeshlab's version left out"),
    M("K23", "cache", CACHE, "    return sorted(out.items())\n", "    return list(out.items())\n", "files not sorted"),
    # The key's files are hashed by sources.hash_file now (cache.file_sha256 only hashes packs: K28).
    M("K24", "cache", SRC, "            h.update(chunk)\n            left -= len(chunk)\n",
      "            h.update(chunk)\n            left = 0\n",
      "only the first MiB of a file hashed"),
    M("K25", "cache", CACHE, 'if file_sha256(pack) != ident.get("sha256"):', "if False:",
      "hit test: a new file of the same size is a hit"),
    M("K26", "cache", CACHE, 'return False, f"pack does not open ({err})", rec', 'return True, "", rec',
      "hit test: a pack the reader refuses is a hit"),
    M("K27", "cache", CACHE, 'if st.st_size != ident.get("size"):', 'if st.st_size < ident.get("size"):',
      "hit test: a grown pack is a hit"),
    M("K28", "cache", CACHE, "        for chunk in iter(lambda: f.read(1 << 20), b\"\"):\n            h.update(chunk)\n",
      "        h.update(f.read(1 << 20))\n", "hit test: a copied pack compared by its first MiB only"),
    *[M(f"K{31 + i}", "cache", PIPE, '        d["ratios"] = None if self.ratios is None else list(self.ratios)\n        if self',
        f'        d["ratios"] = None if self.ratios is None else list(self.ratios)\n        d.pop("{name}")\n        if self',
        f"setting {name} left out")
      for i, name in enumerate(["imposter_tile_px", "hull", "reunwrap", "baked_texture_px", "hausdorff_samples",
                                "error_max_rel", "imposter", "ratios", "geometry"])],
    M("K40", "cache", PIPE, 'if self.imposter_layout == "default":  # absent',
      'if True:  # absent', "setting imposter_layout left out"),

    # --- the camera (runtime/camera.py) -----------------------------------------------------------
    M("C1", "camera", CAM, "t = math.tan(math.radians(self.fov_y_deg) / 2.0) if not self.orthographic else self.half_height",
      "t = math.tan(math.radians(self.fov_y_deg)) if not self.orthographic else self.half_height", "rays: full fov"),
    M("C2", "camera", CAM, "x = ((ox * (2.0 / w) - 1.0) * self.aspect * t)", "x = ((ox * (2.0 / w) - 1.0) * t)",
      "rays: aspect left out"),
    M("C3", "camera", CAM, "y = ((1.0 - oy * (2.0 / h)) * t)", "y = ((oy * (2.0 / h) - 1.0) * t)", "rays: rows flipped"),
    M("C4", "camera", CAM, "return np.cross(self.forward, self.up)", "return np.cross(self.up, self.forward)",
      "right = up x forward (mirrored)"),
    M("C5", "camera", CAM, "origins = self.position + x[:, None] * r + y[:, None] * u",
      "origins = self.position.astype(np.float32) + x[:, None] * r + y[:, None] * u",
      "orthographic origins through float32"),
    M("C6", "camera", CAM, "offsets = np.array([[0.5, 0.5]])", "offsets = np.array([[0.0, 0.0]])",
      "pixel corner instead of centre"),
    M("C7", "camera", CAM, "row = (pixels // w).astype(np.float64)", "row = (pixels // self.height).astype(np.float64)",
      "pixel rows from the height"),
    M("C8", "camera", CAM, "tw = t * self.aspect", "tw = t", "frustum: aspect left out"),
    M("C9", "camera", CAM, "planes.append(np.concatenate([n / np.linalg.norm(n), [0.0]]))",
      "planes.append(np.concatenate([n, [0.0]]))", "frustum planes not normalised"),
    M("C10", "camera", CAM, "return np.array([[*r, hw], [*(-r), hw], [*u, hh], [*(-u), hh], [*f, 0.0]])",
      "return np.array([[*r, hh], [*(-r), hh], [*u, hw], [*(-u), hw], [*f, 0.0]])", "orthographic frustum w/h swapped"),
    M("C11", "camera", CAM, "col = (xs / self.aspect + 1.0) * 0.5 * self.width", "col = (xs * self.aspect + 1.0) * 0.5 * self.width",
      "project: aspect inverted"),
    M("C12", "camera", CAM, "row = (1.0 - ys) * 0.5 * self.height", "row = (1.0 + ys) * 0.5 * self.height",
      "project: rows flipped"),
    M("C13", "camera", CAM, "return ViewParams(self.position, self.height,", "return ViewParams(self.position, self.width,",
      "selection told the width, not the height"),
    M("C14", "camera", CAM, "return (self.width, self.height, self.projection,", "return (self.height, self.projection,",
      "key without the width"),
    M("C15", "camera", CAM, "        u = u - f * float(u @ f)\n", "        u = u - 0.0 * f\n", "up not made orthogonal"),
    M("C16", "camera", LOD, "return np.all(dist >= -np.asarray(radii)[:, None], axis=1)",
      "return np.all(dist >= np.asarray(radii)[:, None], axis=1)", "culling: sphere must be inside by its radius"),
    M("C17", "camera", CAM, "origins = np.broadcast_to(self.position, directions.shape).copy()",
      "origins = np.broadcast_to(self.position.astype(np.float32), directions.shape).astype(np.float64)",
      "perspective origins through float32"),
    M("C18", "camera", CAM, "directions *= 1.0 / np.linalg.norm(directions, axis=1, keepdims=True)", "pass",
      "directions not normalised"),
    M("C19", "camera", CAM, "return self.width / self.height", "return self.height / self.width", "aspect inverted"),
    M("C20", "camera", CAM, "f = np.asarray(target, dtype=np.float64) - p", "f = p - np.asarray(target, dtype=np.float64)",
      "look_at looks away"),
    M("C21", "camera", CAM, "ox = col[:, None] + off[:, :, 0]", "ox = col[:, None] + off[:, :, 1]",
      "per-pixel offsets: x from y"),
    M("C22", "camera", CAM, "planes.append(np.concatenate([f, [0.0]]))", "planes.append(np.concatenate([-f, [0.0]]))",
      "near plane facing backwards"),
    M("C24", "camera", CAM, 'object.__setattr__(self, "up", u / np.linalg.norm(u))', 'object.__setattr__(self, "up", u)',
      "up not unit"),
    M("C25", "camera", CAM, "def look_at(cls, position, target, up=(0.0, 0.0, 1.0), **kwargs)",
      "def look_at(cls, position, target, up=(0.0, 1.0, 0.0), **kwargs)", "look_at's default up +Y"),
    M("C23", "camera", CAM, "n = f * tan + sgn * side", "n = f * tan - sgn * side", "left and right planes swapped"),

    # --- the plan (runtime/plan.py) and partial packs at run time ----------------------------------
    M("L1", "plan", PLAN, "    reach[:, 0] = True\n", "    reach[:, :] = True\n",
      "every level taken as a possible current level (no fixpoint: too conservative)"),
    M("L2", "plan", PLAN, "reach[isub, got + 1] = True  # the first value", "pass  # the first value",
      "levels strictly between an interval's ends never found"),
    M("L3", "plan", PLAN, "    parts.append((d0, d0.copy()))\n", "",
      "the scene's own camera left out"),
    M("L4", "plan", PLAN, "far = np.maximum(_norm(ap), _norm(points - b))", "far = _norm(ap)",
      "a segment's farthest point is its start"),
    M("L5", "plan", PLAN, "far = _norm(np.maximum(np.abs(points - lo), np.abs(points - hi)))",
      "far = _norm(points - hi)", "a box's farthest point is its max corner"),
    M("L6", "plan", PLAN, "np.maximum(0.0, lo - margin_world - MARGIN_REL * lo)",
      "np.maximum(0.0, lo + margin_world + MARGIN_REL * lo)", "the margin shrinks the interval"),
    M("L7", "plan", PLAN, "need = TEXELS_PER_PX * max(float(size_px), float(imposter_px))",
      "need = TEXELS_PER_PX * float(size_px)", "the tile below what imposter_px needs"),
    M("L8", "plan", PLAN, "np.minimum.at(imp_near, idx[at_imp], lo[at_imp])",
      "np.minimum.at(imp_near, idx[at_imp], hi[at_imp])", "the imposter's nearest distance from the far end"),
    M("L9", "plan", PLAN, "reach_world = req.extent_world + float(np.max(req.scales)) * float(np.linalg.norm(center_obj))",
      "reach_world = 0.0", "no float32 margin for a scene far from its origin"),
    M("L15", "plan", PLAN, "        for current in range(-1, L + 1):\n", "        for current in range(L, L + 1):\n",
      "the coverage skipped where instances that are the imposter stay one (not where every one becomes one)"),
    M("L16", "plan", PLAN, "    near = np.min(lo, axis=0)\n", "    near = np.max(lo, axis=0)\n",
      "the coverage skipped from the farthest part of the camera set's nearest distances"),
    M("L10", "plan", LOD, "out[lv + 1] = finer[-1] if finer else min(avail)",
      "out[lv + 1] = finer[0] if finer else min(avail)", "the finest held level, not the nearest finer"),
    M("L11", "plan", LOD, "out[lv + 1] = finer[-1] if finer else min(avail)",
      "out[lv + 1] = finer[-1] if finer else max(avail)", "the coarsest held level when none is finer"),
    M("L12", "plan", "runtime/scene.py", "fast(i, g)(cam, view.orthographic, rule, g.selected))",
      "fast(i, g)(cam, view.orthographic, rule, g.level))", "hysteresis on the drawn level, not the selected one"),
    M("L13", "plan", "runtime/scene.py", "            if not g.partial:\n                out.append(lv)\n                continue\n",
      "            out.append(lv)\n            continue\n", "partial packs not mapped: unheld levels drawn"),
    M("L14", "plan", "runtime/scene.py", "misses = sum(int(np.count_nonzero((g.selected >= 0) & (g.selected != g.level)))",
      "misses = sum(int(np.count_nonzero((g.selected > 0) & (g.selected != g.level)))", "LOD0 misses not counted"),
    M("P44", "pack", PACK, "        return isinstance(m, Mapping) and m.get(\"quantized\") is not None",
      "        return True", "every blob's finite check skipped"),
    # --- the imposter's slab calibration (bake/calibrate.py, its reader and tracer side) ----------
    M("SL1", "calibrate", "bake/calibrate.py",
      "lo[q], hi[q] = (value_range[0], 1.0) if before[q] > 0 else (1.0, value_range[1])",
      "lo[q], hi[q] = (value_range[0], 1.0) if before[q] < 0 else (1.0, value_range[1])", "the bisection searches the wrong side of 1"),
    M("SL2", "calibrate", "bake/calibrate.py", "                if b[q] > 0:\n                    hi[q] = mids[q]",
      "                if b[q] > 0:\n                    lo[q] = mids[q]", "the bisection keeps the wrong half"),
    M("SL3", "calibrate", "bake/calibrate.py", "        if abs(before[q]) > tolerance:", "        if abs(before[q]) > 10 * tolerance:",
      "a knot 6 % off kept at scale 1"),
    M("SL8", "calibrate", "bake/calibrate.py", "or abs(at_end) < abs(before) - TOLERANCE", "or False",
      "the range's end only where it halves the difference"),
    M("SL9", "calibrate", "bake/calibrate.py", "return abs(at_end) <= abs(before) / 2 or", "return False or",
      "the range's end not where it halves the difference"),
    M("SL4", "calibrate", IMP, "if not (_numbers(ks) and all(lo <= float(x) <= hi for x in ks)):\n                raise self._fail(f\"slab_scale",
      "if not (_numbers(ks) and all(lo <= float(x) for x in ks)):\n                raise self._fail(f\"slab_scale",
      "a table's scale above the range read"),
    M("SL5", "calibrate", "runtime/native.py", "knot_sin = _c(np.sin(np.radians(np.asarray(elev, dtype=np.float64))), np.float32)",
      "knot_sin = _c(np.radians(np.asarray(elev, dtype=np.float64)), np.float32)", "knots handed over as radians, not sines"),
    M("SL6", "calibrate", PIPE, "if calibration is not None and calibration.slab_scale != 1.0:",
      "if calibration is not None and calibration.slab_scale == 1.0:", "the fitted scale not written"),
    M("SL7", "calibrate", "runtime/pack_write.py", "    if isinstance(imp, Mapping) and \"slab_scale\" in imp:",
      "    if isinstance(imp, Mapping) and \"slab_scale\" in imp and False:", "a pack with a slab scale labelled below 1.5"),
    # --- a scene-aware bake calibrates at the knots its scene's rays take -------------------------
    M("EK1", "calibrate", "bake/calibrate.py", "    first = max([q for q in range(K) if ELEVATIONS_DEG[q] <= lo], default=0)",
      "    first = max([q for q in range(K) if ELEVATIONS_DEG[q] < lo], default=0)", "a knot at the range's end left out",
      ("tests/test_plan.py::test_the_knots_a_range_of_elevations_uses",)),
    M("EK2", "calibrate", PIPE, "                                                elevation_range_deg=None if pack_plan is None\n",
      "                                                elevation_range_deg=None if True\n", "a scene-aware bake fits every knot",
      ("tests/test_plan_cli.py::test_a_scene_aware_bake_holds_what_the_plan_selects_and_records_for_what",)),
    M("EK3", "plan", PLAN, "    spread = np.where(near > r, spread, 180.0)", "    spread = 0.0 * spread",
      "the spheres' angular radius not added"),
    M("EK4", "plan", PLAN, "    e_lo = np.degrees(np.arctan2(dz_lo, np.where(dz_lo >= 0.0, h_far, h_near)))",
      "    e_lo = np.degrees(np.arctan2(dz_lo, np.where(dz_lo >= 0.0, h_near, h_far)))", "the lowest elevation at the wrong distance"),
    # --- the alpha scale (format 1.6): its fit, reader, hand-over and writer ---------------------
    M("AS1", "calibrate", "bake/calibrate.py",
      "alphas, after = _bisect_knots(lambda a, at: biases(scales, at, a), b_slab, ALPHA_RANGE, range_end=False,\n"
      "                                  tolerance=ALPHA_TOLERANCE)",
      "alphas, after = [1.0] * K, b_slab", "no alpha fit"),
    M("AS10", "calibrate", "bake/calibrate.py", "                                  tolerance=ALPHA_TOLERANCE)",
      "                                  tolerance=3 * ALPHA_TOLERANCE)", "no alpha scale where the slabs leave 1-3 %"),
    M("AS2", "calibrate", "bake/calibrate.py", "                if range_end and take_range_end(before[q], b_end[q]):",
      "                if take_range_end(before[q], b_end[q]):", "the alpha fit takes its range's end"),
    M("AS3", "calibrate", "bake/calibrate.py", "            i = (g if ordinals is None else ordinals[g]) * len(cams) + j",
      "            i = g * len(cams) + j", "a knot measured alone sees other draws"),
    M("AS4", "calibrate", "runtime/native.py", "        knot_alpha = None if alphas is None else _c(alphas, np.float32)",
      "        knot_alpha = None", "alpha scales not handed to the tracer"),
    M("AS5", "calibrate", IMP, "            return table, (float(a),) * len(table[0])",
      "            return table, (float(a),)", "a single alpha scale not spread over the slab knots"),
    M("AS6", "calibrate", IMP, "                table = (knots, table[1] * len(knots))",
      "                pass", "a single slab scale not spread over the alpha knots"),
    M("AS7", "calibrate", IMP, "            if not (_numbers(ks) and all(lo <= float(x) <= hi for x in ks)):\n                raise self._fail(f\"alpha_scale",
      "            if not (_numbers(ks) and all(lo <= float(x) for x in ks)):\n                raise self._fail(f\"alpha_scale",
      "an alpha table's scale above the range read"),
    M("AS8", "calibrate", PIPE, "if calibration is not None and calibration.alpha_scale is not None:",
      "if calibration is not None and calibration.alpha_scale is None:", "the fitted alpha scale not written"),
    M("AS9", "calibrate", "runtime/pack_write.py", "    if isinstance(imp, Mapping) and \"alpha_scale\" in imp:",
      "    if isinstance(imp, Mapping) and \"alpha_scale\" in imp and False:", "a pack with an alpha scale labelled below 1.6"),
    M("NT1", "native", "runtime/native.py", "    return int(lib.inl_device_packet(dev))", "    return 16",
      "the packet width reported as 16 whatever the device traces"),
    M("NT2", "native", "runtime/native.py",
      "    failed = [line for line in lines[1:] if any(w in line for w in _REPORT_FAILS)] or lines[1:]",
      "    failed = lines[1:]", "a failed self-test's note keeps every line of the report"),
]


# ----------------------------------------------------------------------------------------------
# The temporary project
# ----------------------------------------------------------------------------------------------

class Copy:
    """A copy of the project in a temporary folder, importable as ``instlod`` through a shim."""

    def __init__(self, base: Path):
        self.base = base
        self.repo = base / "repo"
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache", "*.egg-info")
        for name in COPY:
            if (ROOT / name).exists():
                shutil.copytree(ROOT / name, self.repo / name, ignore=ignore, symlinks=True)
        shutil.copy2(ROOT / "pyproject.toml", self.repo / "pyproject.toml")
        shim = base / "shim" / "instlod"
        shutil.copytree(ROOT / "instlod", shim, ignore=ignore)
        for pkg, folder in PACKAGES.items():
            (shim / pkg).symlink_to(self.repo / folder, target_is_directory=True)
        self.env = dict(os.environ, PYTHONPATH=str(base / "shim"), PYTHONDONTWRITEBYTECODE="1",
                        PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "osmesa"))

    def imported_from(self) -> str:
        code = ("import os, instlod.runtime.lod as m, instlod.bake.cache as c\n"
                "print(os.path.realpath(m.__file__)); print(os.path.realpath(c.__file__))")
        out = subprocess.run([sys.executable, "-c", code], env=self.env, cwd=self.repo, capture_output=True,
                             text=True, check=True)
        return out.stdout

    def pytest(self, tests: list[str], timeout: float) -> tuple[str, float, str]:
        """('passed' | 'failed' | 'timeout', seconds, first failure line)."""
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "--no-header", "-rf", *tests]
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=self.repo, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, start_new_session=True)
        try:
            out, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            return "timeout", time.perf_counter() - t, f"no result in {timeout:g} s"
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # stray children (forkservers, workers)
            except ProcessLookupError:
                pass
        seconds = time.perf_counter() - t
        if proc.returncode == 0:
            return "passed", seconds, ""
        first = next((ln for ln in out.splitlines() if ln.startswith(("FAILED", "ERROR"))), out.strip()[-200:])
        return "failed", seconds, first

    def apply(self, m: Mutant) -> str:
        """Apply ``m``; returns the original text of the file (for :meth:`restore`)."""
        path = self.repo / m.file
        text = path.read_text()
        if text.count(m.original) != 1:
            raise ValueError(f"{m.id}: the original snippet occurs {text.count(m.original)} times in {m.file}")
        path.write_text(text.replace(m.original, m.replacement))
        return text

    def restore(self, m: Mutant, text: str) -> None:
        (self.repo / m.file).write_text(text)


def check_snippets(mutants) -> list[str]:
    problems = []
    for m in mutants:
        n = (ROOT / m.file).read_text().count(m.original)
        if n != 1:
            problems.append(f"{m.id} ({m.file}): original snippet found {n} times")
        if m.original == m.replacement:
            problems.append(f"{m.id}: replacement equals the original")
        if m.cls not in CLASS_TESTS:
            problems.append(f"{m.id}: unknown class {m.cls!r}")
    ids = [m.id for m in mutants]
    problems += [f"duplicate id {i}" for i in sorted({i for i in ids if ids.count(i) > 1})]
    return problems


def run(mutants, *, jobs: int, timeout: float, say) -> list[dict]:
    tmp = Path(tempfile.mkdtemp(prefix="instlod-mutation-"))
    try:
        copies = [Copy(tmp / f"copy{i}") for i in range(jobs)]
        where = copies[0].imported_from()
        if where.count(str(copies[0].repo.resolve())) != 2:
            raise RuntimeError(f"the copy is not what gets imported:\n{where}")
        classes = sorted({m.cls for m in mutants})
        say(f"baseline: the tests of {', '.join(classes)} on the unmutated copy")
        for cls in classes:
            status, seconds, first = copies[0].pytest(CLASS_TESTS[cls], timeout)
            if status != "passed":
                raise RuntimeError(f"the {cls} tests do not pass unmutated ({status}): {first}")
            say(f"  {cls}: passed in {seconds:.1f} s")
        free = list(copies)
        lock = threading.Lock()

        def one(m: Mutant) -> dict:
            with lock:
                c = free.pop()
            try:
                text = c.apply(m)
                try:
                    status, seconds, first = c.pytest(tests_of(m), timeout)
                finally:
                    c.restore(m, text)
            finally:
                with lock:
                    free.append(c)
            result = {**asdict(m), "status": "survived" if status == "passed" else "killed",
                      "how": status, "seconds": round(seconds, 1), "first_failure": first}
            say(f"  {m.id:4s} {result['status']:8s} {seconds:5.1f} s  {m.what}"
                + (f"  [{first[:90]}]" if first and result["status"] == "killed" else ""))
            return result

        with cf.ThreadPoolExecutor(jobs) as pool:
            results = list(pool.map(one, mutants))
        return results
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def table(results: list[dict]) -> str:
    lines = ["| class | mutants | killed | survived |", "|---|---|---|---|"]
    for cls in CLASS_TESTS:
        rs = [r for r in results if r["cls"] == cls]
        if rs:
            k = sum(r["status"] == "killed" for r in rs)
            lines.append(f"| {cls} | {len(rs)} | {k} | {len(rs) - k} |")
    k = sum(r["status"] == "killed" for r in results)
    lines.append(f"| **all** | **{len(results)}** | **{k}** | **{len(results) - k}** |")
    survivors = [r for r in results if r["status"] == "survived"]
    if survivors:
        lines += ["", "Survived:"] + [f"- {r['id']} ({r['file']}): {r['what']}" for r in survivors]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--class", dest="classes", nargs="*", choices=sorted(CLASS_TESTS), help="only these classes")
    ap.add_argument("--only", nargs="*", help="only these mutant ids")
    ap.add_argument("-j", "--jobs", type=int, default=1, help="project copies run in parallel (default 1)")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per test run (default 600)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--check", action="store_true", help="check that every snippet applies, and exit")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    mutants = [m for m in MUTANTS if (not args.classes or m.cls in args.classes)
               and (not args.only or m.id in args.only)]
    # --check checks every mutant; a run, the mutants it runs (so one class's stale snippet does not
    # stop another class's run).
    problems = check_snippets(MUTANTS if args.check else mutants)
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return 2
    if args.check:
        print(f"{len(MUTANTS)} mutants, every snippet occurs once")
        return 0
    if args.list:
        for m in mutants:
            print(f"{m.id:4s} {m.cls:9s} {m.file:22s} {m.what}")
        return 0
    t = time.perf_counter()
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    say(f"{len(mutants)} mutants, {args.jobs} job(s)")
    results = run(mutants, jobs=max(1, args.jobs), timeout=args.timeout, say=say)
    print(table(results))
    print(f"\n{sum(r['status'] == 'killed' for r in results)}/{len(results)} killed in "
          f"{time.perf_counter() - t:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0 if all(r["status"] == "killed" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
