"""The top-level API resolves every advertised name to the library object it documents."""

import pytest

import posereg


@pytest.mark.parametrize("name", [n for n in posereg.__all__ if n != "__version__"])
def test_public_names_resolve(name):
    obj = getattr(posereg, name)
    assert callable(obj)
    assert obj.__module__.startswith("posereg")


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError):
        posereg.no_such_thing  # noqa: B018


def test_the_cli_loads_neither_torch_nor_open3d_until_a_command_needs_them():
    import subprocess
    import sys

    heavy = "('torch', 'open3d', 'trimesh')"
    code = f"import sys, posereg.cli; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
