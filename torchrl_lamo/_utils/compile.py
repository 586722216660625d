"""``torch.compile`` of a policy, in place, with the same state-dict keys (``--compile``).

What is compiled (:func:`compile_policy`):

* a :class:`~torchrl_lamo.LaMoActor` (anything with ``predict`` and ``backbone.forward_embeds``):
  its tensor-level forward ``predict`` -- token embeddings, the LM blocks (LoRA included), the
  action head -- as **one full graph** (``fullgraph=True``), forward and backward. The
  TensorDict plumbing of ``forward`` stays eager. ``predict`` becomes an instance attribute,
  so ``actor(td)``, the loss and the evaluator's policy all run the compiled graph, and
  ``state_dict()`` keys do not change (no ``_orig_mod.`` prefix): checkpoints load the same
  with and without compile.
  If the full graph cannot be traced (a graph break, e.g. in a future peft or transformers),
  the first call falls back to compiling the LM's ``backbone.forward_embeds`` alone (graph
  breaks allowed) with the embeddings and head eager; if the backend itself fails, to eager.
  A warning says so and ``info["target"]`` records what runs.
* any other module (the DT / BC policies): ``module.compile()`` (``nn.Module.compile``; its
  ``forward`` with graph breaks allowed; keys unchanged as well).

Shapes are specialised (``dynamic=False``): the training batch and the evaluation batch each
get their own graph, as do train/eval mode and grad/no-grad (4 graphs in a typical run).
Numerics: compiled kernels reorder float reductions (~1e-6 relative in fp32), and inductor
draws dropout from its own RNG stream, so a compiled run is not bit-identical to an eager one.
"""

from __future__ import annotations

import os
import shutil
import warnings

import torch

__all__ = ["COMPILE_MODES", "check_compile_support", "compile_policy", "uncompile_policy", "compile_info"]

COMPILE_MODES = ("default", "reduce-overhead", "max-autotune-no-cudagraphs")
_INFO_ATTR = "_torchrl_lamo_compile_info"


def _backends() -> list[str]:
    import torch._dynamo

    return list(torch._dynamo.list_backends(exclude_tags=()))


def _cxx_compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return name
    return None


def check_compile_support(device, mode: str = "default", backend: str = "inductor", *,
                          device_checks: bool = True) -> None:
    """Raise a one-line :class:`ValueError` when ``torch.compile(mode, backend)`` cannot run on ``device``
    (``device_checks=False``: only what does not depend on the device)."""
    import torch._dynamo

    device = torch.device(device)
    if mode not in COMPILE_MODES:
        raise ValueError(f"--compile-mode {mode}: choose one of {', '.join(COMPILE_MODES)}.")
    if not torch._dynamo.is_dynamo_supported():
        import sys

        raise ValueError(f"--compile: torch.compile is not supported by torch {torch.__version__} on Python "
                         f"{sys.version.split()[0]} / {sys.platform}; drop --compile.")
    if backend not in _backends():
        raise ValueError(f"--compile-backend {backend}: unknown; choose one of {', '.join(sorted(_backends()))}.")
    if mode != "default" and backend != "inductor":
        raise ValueError(f"--compile-mode {mode} is an inductor mode; use it with --compile-backend inductor.")
    if not device_checks:
        return
    if mode == "reduce-overhead" and device.type != "cuda":
        raise ValueError(f"--compile-mode reduce-overhead uses CUDA graphs and needs a CUDA device, not {device}; "
                         "use --compile-mode default or max-autotune-no-cudagraphs.")
    if backend == "inductor" and device.type == "cpu" and _cxx_compiler() is None:
        raise ValueError("--compile on CPU: inductor needs a C++ compiler (c++, g++ or clang++ on PATH, or $CXX); "
                         "install one, or use --compile-backend aot_eager.")
    if backend == "inductor" and device.type == "cuda":
        try:
            import triton  # noqa: F401
        except ImportError:
            raise ValueError("--compile on CUDA: inductor needs the triton package (pip install triton).") from None


def _compile(fn, *, mode: str, backend: str, fullgraph: bool):
    return torch.compile(fn, fullgraph=fullgraph, dynamic=False, backend=backend,
                         mode=mode if backend == "inductor" else None)


class _StagedCompile:
    """``LaMoActor.predict``, compiled as one graph; on a graph break the LM forward alone; on a
    backend failure eager (see the module docstring)."""

    def __init__(self, actor: torch.nn.Module, info: dict, mode: str, backend: str):
        self.eager = type(actor).predict.__get__(actor)  # the class's method, bound: not this wrapper
        self.backbone = actor.backbone
        self.info, self.mode, self.backend = info, mode, backend
        self.full = _compile(self.eager, mode=mode, backend=backend, fullgraph=True)
        self.stage = "full"

    def __call__(self, *args, **kwargs):
        if self.stage == "full":
            import torch._dynamo.exc as exc

            try:
                return self.full(*args, **kwargs)
            except exc.Unsupported as err:  # a graph break under fullgraph=True
                out = self.eager(*args, **kwargs)  # a genuine error of the inputs raises here, stage unchanged
                self._fall_back("inner", err)
                return out
            except exc.TorchDynamoException as err:  # the backend failed (BackendCompilerFailed, InductorError)
                out = self.eager(*args, **kwargs)
                self._fall_back("eager", err)
                return out
        return self.eager(*args, **kwargs)

    def _fall_back(self, stage: str, err: Exception) -> None:
        why = f"{type(err).__name__}: {str(err).strip().splitlines()[0] if str(err).strip() else ''}"[:300]
        self.stage = stage
        if stage == "inner":
            self.backbone.forward_embeds = _compile(type(self.backbone).forward_embeds.__get__(self.backbone),
                                                    mode=self.mode, backend=self.backend, fullgraph=False)
            self.info["target"] = "backbone.forward_embeds"
        else:
            self.info["target"] = "eager"
        self.info["fallback_reason"] = why
        warnings.warn(f"torch.compile of LaMoActor.predict as one graph failed ({why}); running "
                      f"{'the LM forward (backbone.forward_embeds) compiled' if stage == 'inner' else 'eager'} "
                      "instead.", RuntimeWarning, stacklevel=3)


def compile_info(module: torch.nn.Module) -> dict:
    """What :func:`compile_policy` did to ``module`` (``{"enabled": False}`` if nothing)."""
    return getattr(module, _INFO_ATTR, None) or {"enabled": False}


def compile_policy(module: torch.nn.Module, *, mode: str = "default", backend: str = "inductor") -> dict:
    """Compile ``module`` in place (idempotent); returns the live ``info`` dict:
    ``{"enabled", "mode", "backend", "dynamic", "target", "fallback_reason"}``."""
    info = getattr(module, _INFO_ATTR, None)
    if info is not None:
        return info
    info = {"enabled": True, "mode": mode, "backend": backend, "dynamic": False, "target": None,
            "fallback_reason": None}
    backbone = getattr(module, "backbone", None)
    if callable(getattr(type(module), "predict", None)) and callable(getattr(backbone, "forward_embeds", None)):
        module.predict = _StagedCompile(module, info, mode, backend)
        info["target"] = f"{type(module).__name__}.predict (fullgraph)"
    else:
        module.compile(fullgraph=False, dynamic=False, backend=backend, mode=mode if backend == "inductor" else None)
        info["target"] = f"{type(module).__name__}.forward (nn.Module.compile)"
    object.__setattr__(module, _INFO_ATTR, info)
    return info


def uncompile_policy(module: torch.nn.Module) -> None:
    """Undo :func:`compile_policy` (the module runs eagerly again)."""
    if getattr(module, _INFO_ATTR, None) is None:
        return
    staged = module.__dict__.pop("predict", None)
    if isinstance(staged, _StagedCompile):
        staged.backbone.__dict__.pop("forward_embeds", None)
    if getattr(module, "_compiled_call_impl", None) is not None:
        module._compiled_call_impl = None
    object.__delattr__(module, _INFO_ATTR)
