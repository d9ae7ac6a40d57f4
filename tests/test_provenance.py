"""Input hashes of summary.json (bacttrack.provenance)."""

import hashlib

import numpy as np

from bacttrack.provenance import hash_inputs


def test_hash_inputs_matches_hashlib_on_several_files(tmp_path):
    paths = []
    for i, size in enumerate((0, 10, 5 << 20)):  # empty, tiny, several read blocks
        p = tmp_path / f"f{i}.bin"
        p.write_bytes(np.random.default_rng(i).bytes(size))
        paths.append(p)
    got = hash_inputs(paths)()
    assert got == {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def test_hash_inputs_leaves_out_a_file_it_cannot_read(tmp_path):
    ok = tmp_path / "ok.bin"
    ok.write_bytes(b"abc")
    got = hash_inputs([tmp_path / "missing.tif", ok])()
    assert got == {str(ok): hashlib.sha256(b"abc").hexdigest()}
