"""Named model sets: the server-side registry that sessions and ``dfvo run --model-set`` pick from.

A model set names a depth model and a flow source: an ONNX flow model, or ``None`` for OpenCV's DIS
(chosen by measurement for the default set, see ``models/zoo/README.md``). The built-in sets use the
files committed in ``models/zoo``; a deployment adds its own by pointing ``DFVO_MODEL_DIR`` (or
``--model-dir``) at a folder with one sub-folder per set holding ``depth*.onnx`` and/or ``flow*.onnx``
(for example the output of ``dfvo export-models``). Clients only ever send a set's name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["DEFAULT_SET", "ZOO_DIR", "ModelSet", "UnknownModelSetError", "model_sets", "resolve_model_set"]

ZOO_DIR = Path(__file__).resolve().parent / "zoo"
DEFAULT_SET = "default"
KITTI_NC_DEPTH_FILE = "dfvo-depth-s-v1.onnx"  # KITTI-trained, CC BY-NC-SA 3.0: default, kitti-nc and dfvo-s sets
OPEN_DEPTH_FILE = "dfvo-depth-open-v1.onnx"  # renders + TUM RGB-D, CC BY 4.0: the open set (hand-held, indoors)
FLOW_FILE = "dfvo-flow-s-v1.onnx"  # shares kitti-nc's encoder, CC BY-NC-SA 3.0


class UnknownModelSetError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True)
class ModelSet:
    name: str
    depth: Path | None  # an ONNX depth model; None = no depth network
    flow: Path | None  # an ONNX flow model; None = DIS
    description: str = ""


def _builtin() -> dict[str, ModelSet]:
    kitti = ZOO_DIR / KITTI_NC_DEPTH_FILE
    flow = ZOO_DIR / FLOW_FILE
    sets = {
        DEFAULT_SET: ModelSet(DEFAULT_SET, kitti, None,
                              "dfvo-depth-s depth network (KITTI-trained, CC BY-NC-SA 3.0) + DIS flow (measured best)"),
        "kitti-nc": ModelSet("kitti-nc", kitti, None,
                             "the default set by its licence's name: dfvo-depth-s (CC BY-NC-SA 3.0) + DIS flow"),
    }  # fmt: skip
    if (ZOO_DIR / OPEN_DEPTH_FILE).is_file():  # metres indoors, any licence; not for driving (its card)
        sets["open"] = ModelSet("open", ZOO_DIR / OPEN_DEPTH_FILE, None,
                                "dfvo-depth-open (renders + TUM RGB-D, CC BY 4.0; hand-held and indoors) + DIS flow")
    if flow.is_file():  # the project's flow network: an option, DIS gives better VO (models/zoo/README.md)
        sets["dfvo-s"] = ModelSet("dfvo-s", kitti, flow, "dfvo-depth-s + dfvo-flow-s networks (CC BY-NC-SA 3.0)")
    return sets


def _pick(folder: Path, prefix: str) -> Path | None:
    # a decoder follows its features graph; an INT8 variant (x.int8.onnx) its FP32 model (models.quantize)
    files = sorted(p for p in folder.glob(f"{prefix}*.onnx") if "decoder" not in p.name and ".int8." not in p.name)
    return files[0] if files else None


def model_sets(model_dir: Path | None = None) -> dict[str, ModelSet]:
    """Built-in sets, plus one per sub-folder of ``model_dir`` (a folder's name is its set's name)."""
    sets = _builtin()
    if model_dir is not None and model_dir.is_dir():
        for folder in sorted(p for p in model_dir.iterdir() if p.is_dir()):
            depth, flow = _pick(folder, "depth"), _pick(folder, "flow")
            if depth is not None or flow is not None:
                sets[folder.name] = ModelSet(folder.name, depth, flow, f"from {folder}")
    return sets


def resolve_model_set(name: str, model_dir: Path | None = None) -> ModelSet:
    sets = model_sets(model_dir)
    if name not in sets:
        raise UnknownModelSetError(f"unknown model set '{name}'; known: {', '.join(sorted(sets))}")
    return sets[name]
