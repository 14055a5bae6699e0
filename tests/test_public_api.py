"""The Python API a user imports: ``gpsfm_colmap``'s public names."""

from __future__ import annotations


def test_dir_lists_the_public_api():
    import gpsfm_colmap

    names = dir(gpsfm_colmap)
    assert set(gpsfm_colmap.__all__) <= set(names)
    assert "reconstruct" in names and "read_database" in names
