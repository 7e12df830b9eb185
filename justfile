# KURL: `just hil` runs software-in-the-loop episodes, `just test` runs the test suite.
# The first use of any recipe creates .venv and installs what that recipe needs (pinned in constraints.txt).

set shell := ["bash", "-euo", "pipefail", "-c"]

python := ".venv/bin/python"

# numpy picks its SIMD kernels at run time, and its AVX-512 ones round differently from its AVX2 ones: held to AVX2
# (x86-64-v3), a machine with AVX-512 flies, evaluates and hashes what one without does, bit for bit (OpenCV's and ONNX
# Runtime's AVX-512 kernels change nothing here; docs/reproducibility.md). An empty value lets numpy use them all.
export NPY_DISABLE_CPU_FEATURES := env_var_or_default("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL AVX512_SPR")

# PyTorch likewise, on a CPU with AVX-512 (its AVX-512 kernels train other weights; elsewhere it picks AVX2 itself, or
# all the CPU has): the recipes that may import it run {{python_torch}}. An ATEN_CPU_CAPABILITY set by hand wins.
avx512 := `grep -qw avx512f /proc/cpuinfo 2>/dev/null && echo yes || echo no`
python_torch := if avx512 == "yes" { if env_var_or_default("ATEN_CPU_CAPABILITY", "") == "" { "ATEN_CPU_CAPABILITY=avx2 " + python } else { python } } else { python }

# list the recipes
default:
    @just --list

# create .venv with the runtime packages (simulator, controller, ground station)
setup:
    #!/usr/bin/env bash
    set -euo pipefail
    if [ ! -x {{python}} ]; then python3 -m venv .venv; fi
    stamp=.venv/.kurl-runtime
    if [ ! -f $stamp ] || [ constraints.txt -nt $stamp ] || [ pyproject.toml -nt $stamp ]; then
        {{python}} -m pip install --quiet --upgrade pip
        {{python}} -m pip install --quiet -c constraints.txt -e .
        touch $stamp
    fi

# add the camera video's encoder (PyAV: FFmpeg with libx264) to .venv
setup-video: setup
    #!/usr/bin/env bash
    set -euo pipefail
    stamp=.venv/.kurl-video
    if [ ! -f $stamp ] || [ constraints.txt -nt $stamp ] || [ pyproject.toml -nt $stamp ]; then
        {{python}} -m pip install --quiet -c constraints.txt -e '.[video]'
        touch $stamp
    fi

# add the training and test packages (torch CPU build, onnx, pytest, MAVProxy, PyAV) to .venv
setup-dev: setup
    #!/usr/bin/env bash
    set -euo pipefail
    stamp=.venv/.kurl-dev
    if [ ! -f $stamp ] || [ constraints.txt -nt $stamp ] || [ pyproject.toml -nt $stamp ]; then
        {{python}} -m pip install --quiet -c constraints.txt -e '.[train,dev,video]'
        # MAVProxy is the interoperability peer of the tests; run headless it needs none of its GUI deps
        # (vtk, full opencv), so it goes in without them.
        {{python}} -m pip install --quiet --no-deps -c constraints.txt MAVProxy
        touch $stamp
    fi

# software-in-the-loop: simulator and onboard controller as separate processes over Zenoh (--video, --vehicles N)
hil *ARGS: setup
    #!/usr/bin/env bash
    set -euo pipefail
    case " {{ARGS}} " in *" --video "*) just setup-video ;; esac
    {{python}} -m sim_bridge.hil {{ARGS}}

# run the onboard controller alone (connects to a simulator over Zenoh)
firmware *ARGS: setup
    {{python}} -m firmware_sim {{ARGS}}

# run the simulator alone (waits for a controller over Zenoh)
sim *ARGS: setup
    {{python}} -m sim_bridge {{ARGS}}

# ground station: monitor | record | replay | summary | cmd
gs *ARGS: setup
    {{python}} -m ground_station {{ARGS}}

# the whole training chain: data -> SRM -> correction model -> PPO -> ONNX export -> quick evaluation
train *ARGS: setup-dev
    {{python_torch}} -m policy_export.train {{ARGS}}

# export a checkpoint to ONNX (with parity checks)
export *ARGS: setup-dev
    {{python_torch}} -m policy_export.export {{ARGS}}

# the paper's experiments, in the world model and in the full simulator
eval *ARGS: setup-dev
    {{python_torch}} -m policy_export.evaluation {{ARGS}}

# benchmarks: one table, reports/bench.json
bench *ARGS: setup-dev
    {{python_torch}} -m benchmarks {{ARGS}}

# hashes of what the code does (lockstep runs, replayed decisions, the world model, tiny-trained weights); --against REV
fingerprint *ARGS: setup-dev
    {{python_torch}} -m benchmarks.fingerprint {{ARGS}}

# fast test suite (CI)
test *ARGS: setup-dev
    {{python}} -m ruff check .
    {{python}} -m ruff format --check .
    {{python_torch}} -m pytest -q {{ARGS}}

# long tests: soak, 100k-case fuzzing, full-size runs
test-slow *ARGS: setup-dev
    {{python_torch}} -m pytest -q -m slow {{ARGS}}

# lint and format check
lint: setup-dev
    {{python}} -m ruff check .
    {{python}} -m ruff format --check .
