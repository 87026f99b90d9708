"""What several benchmarks share: the authors' data (read in place from ../shared/data) and the paper's
start and goal."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "gsutanto_dmp_learn_obs_avoid" / "static_obs"
PRIMITIVE_DIR = SHARED / "learned_prims_params" / "position" / "prim1"
NETWORK_DIR = SHARED / "data_multi_demo_vicon_static" / "trained_NN_params" / "cyl_multi_settings"


def default_model(path: Path) -> Path:
    """The authors' primitive + cylinder network as a project artifact at ``path``."""
    from reactive_dmp.artifacts import ModelArtifact
    from reactive_dmp.coupling import NeuralCoupling, load_authors_network
    from reactive_dmp.dmp import load_authors_primitive

    art = ModelArtifact.from_model("authors-cyl-multi", NeuralCoupling(load_authors_network(NETWORK_DIR)),
                                   load_authors_primitive(PRIMITIVE_DIR))
    art.save(path)
    return path
