"""HDF5's free lists emptied at a step's end (rig.session.freelists)."""

from __future__ import annotations

from rig.session import freelists as FL


def test_the_library_h5py_loaded_is_found_and_collects():
    # h5py is imported, so its libhdf5 is mapped: a miss here means the writer never empties them
    assert any(FL._LIBHDF5.search(p) for p in FL._loaded_paths())
    assert FL.release_free_lists() is True


def test_only_libhdf5_itself_is_taken():
    for name, ok in [
        ("/x/h5py.libs/libhdf5-9e18f0c6.so.320.0.0", True),
        ("/usr/lib/x86_64-linux-gnu/libhdf5.so", True),
        ("/usr/lib/x86_64-linux-gnu/libhdf5_serial.so.103", True),  # Debian's
        ("/usr/lib/x86_64-linux-gnu/libhdf5_serial_hl.so.100", False),
        ("/x/h5py.libs/libhdf5_hl-1a2b3c4d.so.310.0.0", False),
        ("/x/libhdf5-9e18f0c6.so.320.0.0.bak", False),
    ]:
        assert bool(FL._LIBHDF5.search(name)) is ok, name
