"""The notebooks run top to bottom on their small CPU settings (``SMALL = True``), so they
cannot rot: every cell executes and the cells' own asserts hold (``make test-all``)."""

import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOKS = sorted(f for f in os.listdir(os.path.join(ROOT, "notebooks")) if f.endswith(".ipynb"))


@pytest.mark.slow  # 2 cores, cold: ch3 about 17 min (with tune-plan), ch4 8.6 min (three
# compilations of its controller), ch5 about 25 min (the gradient of the WAM's closed loop
# compiles in one cell; 3 min warm)
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_executes(name, tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    path = os.path.join(ROOT, "notebooks", name)
    nb = nbformat.read(path, as_version=4)
    env = {"JAX_COMPILATION_CACHE_DIR": os.path.join(ROOT, ".jax_cache"),
           "MPLBACKEND": "Agg"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        client = nbclient.NotebookClient(nb, timeout=3600, kernel_name="python3",
                                         resources={"metadata": {"path": str(tmp_path)}})
        # run from a copy of the repository layout's point of view: the notebook looks for
        # configs/ in . and ..; point it at the repository root
        os.symlink(os.path.join(ROOT, "configs"), tmp_path / "configs")
        client.execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    assert sum(c.cell_type == "code" for c in nb.cells) >= 4
