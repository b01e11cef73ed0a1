"""Build of detr3d_ops._C, the fused multi-view feature-sampling operator (CPU, C++20, OpenMP).

The build is portable: on x86-64 the vectorised channel loops are compiled three times, for the baseline ISA,
AVX2 and AVX-512F (csrc/cpu_isa.h), and the process picks one when it first runs the op.

Build switches (environment variables read by this file when the extension is compiled):
  DETR3D_NATIVE=1    compile for this machine's CPU (-march=native) instead of the portable default.
  DETR3D_SANITIZE=1  AddressSanitizer + UndefinedBehaviorSanitizer build, every ISA variant included (run with
                     the ASan runtime preloaded; .ci/sanitize runs the op tests under each variant).
  DETR3D_DEBUG=1     -O0 -g, for debuggers.

Run-time switches (read by the built kernel when a process first needs them, no rebuild):
  DETR3D_HUGE_PAGES=0  large feature gradients come from PyTorch's allocator instead of the kernel's own
                       mapping with transparent huge pages requested (the default).
  DETR3D_ISA=default|avx2|avx512f
                       the ISA variant of the vectorised loops. Unset: the widest this CPU supports (what
                       production runs). An unknown or unsupported value makes every op call raise ValueError.
                       detr3d_ops._C.cpu_isa() names the active variant; all give bit-identical results.
"""

import glob
import os

from setuptools import find_packages, setup
from torch.utils.cpp_extension import BuildExtension, CppExtension


def _flags() -> tuple[list[str], list[str]]:
    compile_args = ["-std=c++20", "-fopenmp", "-ffp-contract=off", "-fno-math-errno", "-Wall"]
    link_args = ["-fopenmp"]
    if os.environ.get("DETR3D_DEBUG") == "1":
        compile_args += ["-O0", "-g"]
    else:
        compile_args += ["-O3"]
    if os.environ.get("DETR3D_NATIVE") == "1":
        compile_args += ["-march=native"]
    if os.environ.get("DETR3D_SANITIZE") == "1":
        sanitize = [
            "-fsanitize=address,undefined",
            "-fno-omit-frame-pointer",
            "-fno-sanitize-recover=undefined",
        ]
        compile_args += sanitize + ["-g"]
        link_args += sanitize
    return compile_args, link_args


compile_args, link_args = _flags()

setup(
    name="detr3d",
    version="0.1.0",
    description="DETR3D multi-camera 3D detection on a fused, CPU-vectorised feature-sampling operator",
    packages=find_packages(include=["detr3d", "detr3d.*", "detr3d_ops", "detr3d_ops.*"]),
    package_data={"detr3d": ["datasets/*.json", "configs/*.json"]},
    python_requires=">=3.10",
    install_requires=["torch>=2.4", "numpy", "scipy", "tqdm"],
    extras_require={
        "nuscenes": ["nuscenes-devkit>=1.1.10", "numpy<2"],
        "viz": ["matplotlib"],
        "msda": ["transformers>=5.0"],
        # ONNX export (the dynamo exporter needs onnxscript) and the two CPU runtimes the graphs are tested in
        "export": ["onnx", "onnxscript", "onnxruntime", "openvino", "numpy<2"],
        "test": [
            "pytest",
            "hypothesis",
            "ruff==0.17.7",
            "nuscenes-devkit>=1.1.10",
            "numpy<2",
            "transformers>=5.0",
        ],
    },
    ext_modules=[
        CppExtension(
            name="detr3d_ops._C",
            sources=sorted(glob.glob("csrc/*.cpp")),
            extra_compile_args=compile_args,
            extra_link_args=link_args,
        )
    ],
    cmdclass={"build_ext": BuildExtension.with_options(use_ninja=True)},
    entry_points={"console_scripts": ["detr3d = detr3d.cli:main"]},
)
