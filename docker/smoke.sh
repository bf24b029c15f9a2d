#!/usr/bin/env bash
# make docker-smoke: really build the Dockerfile with podman and run it.
#   1. install podman, buildah, runc, debootstrap (Debian) when missing
#   2. local bookworm base image (docker/base-image.sh; cached after the first run)
#   3. podman build --isolation=chroot --pull=never, torch wheel dir and host CA bundle mounted
#   4. podman run: Python 3.11 + `import thermodepth` + CLI help, `dvc status`,
#      `dvc repro extract` (synthesize + extract), the fast tests
# Env: SMOKE_PYTEST_ARGS (default: -m "not slow"), SMOKE_TEST_TIMEOUT (s, default 1200),
#      SMOKE_REPRO (stages for `dvc repro`, default extract; empty skips),
#      THERMODEPTH_WHEELS (default /opt/wheels),
#      THERMODEPTH_IMAGE, THERMODEPTH_BASE_IMAGE. Prints the time of every step.
set -euo pipefail
cd "$(dirname "$0")/.."

image=${THERMODEPTH_IMAGE:-localhost/thermodepth:smoke}
base=${THERMODEPTH_BASE_IMAGE:-localhost/thermodepth-base:bookworm}
wheels=${THERMODEPTH_WHEELS:-/opt/wheels}
ca_bundle=/etc/ssl/certs/ca-certificates.crt
pytest_args=${SMOKE_PYTEST_ARGS:-}
[[ -n "$pytest_args" ]] || pytest_args='-m "not slow"'
test_timeout=${SMOKE_TEST_TIMEOUT:-1200}
repro_targets=${SMOKE_REPRO-extract}

timings=()
step() { # step NAME CMD...: run, record and print its wall time; returns the command's status
    local name=$1 start=$SECONDS rc=0
    shift
    echo "== $name"
    "$@" || rc=$?
    local took=$((SECONDS - start)) result=ok
    ((rc == 0)) || result="FAILED (exit $rc)"
    timings+=("$(printf '%-34s %4d s  %s' "$name" "$took" "$result")")
    echo "   ($name: $took s, $result)"
    return "$rc"
}
print_timings() {
    echo "== timings"
    ((${#timings[@]} == 0)) || printf '   %s\n' "${timings[@]}"
    echo "   total $SECONDS s"
}
trap print_timings EXIT

install_tools() {
    local missing=()
    for tool in podman buildah runc debootstrap; do
        command -v "$tool" >/dev/null || missing+=("$tool")
    done
    if ((${#missing[@]} == 0)); then
        echo "podman, buildah, runc, debootstrap: present"
        return
    fi
    if [[ $EUID -ne 0 ]] || ! command -v apt-get >/dev/null; then
        echo "error: missing ${missing[*]}; install them (Debian: apt-get install podman buildah runc debootstrap) and run as root" >&2
        exit 1
    fi
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman buildah runc debootstrap >/dev/null
}

if [[ $EUID -ne 0 ]]; then
    echo "error: docker/smoke.sh needs root (rootful podman with chroot isolation, debootstrap)" >&2
    exit 1
fi

build_args=(--isolation=chroot --pull=never --layers --format docker -f Dockerfile -t "$image"
    --build-arg "BASE_IMAGE=$base")
torch_wheel=$(compgen -G "$wheels/torch-2.13.0+cpu-cp311-*.whl" | head -1 || true)
if [[ -n "$torch_wheel" ]]; then
    # wheels on local disk: no need (and often no route) to reach download.pytorch.org
    build_args+=(-v "$wheels:/mnt/wheels:ro" --build-arg EXTRA_FIND_LINKS=/mnt/wheels
        --build-arg TORCH_INDEX=)
    echo "torch wheel: $torch_wheel"
else
    echo "torch wheel: from https://download.pytorch.org/whl/cpu (none in $wheels)"
fi
if [[ -f "$ca_bundle" ]]; then
    # the host's bundle includes the CA of a TLS-intercepting proxy, if there is one
    build_args+=(-v "$ca_bundle:/mnt/host-ca.crt:ro" --build-arg PIP_CA_BUNDLE=/mnt/host-ca.crt)
fi

# podman's default rlimits exceed what this sandbox allows (runc: "error setting rlimit type 7"),
# so ask for the host's hard limits; nproc above kernel.pid_max was refused too (measured:
# hard limit 96362, pid_max 32768, 32768 accepted, 36000 refused). No network: nothing may
# download at run time.
nofile=$(ulimit -Hn)
nproc=$(ulimit -Hu)
pid_max=$(cat /proc/sys/kernel/pid_max 2>/dev/null || echo 32768)
[[ $nofile == unlimited ]] && nofile=1048576
[[ $nproc == unlimited ]] && nproc=$pid_max
((nproc > pid_max)) && nproc=$pid_max
run_args=(--rm --runtime runc --network none --timeout "$test_timeout"
    --ulimit "nofile=$nofile:$nofile" --ulimit "nproc=$nproc:$nproc")

in_image() { podman run "${run_args[@]}" "$image" "$@"; }

check_runtime() { # explicit returns: step's `||` switches errexit off inside
    in_image python -c '
import getpass, sys
import thermodepth, torch
assert sys.version_info[:2] == (3, 11), sys.version
assert getpass.getuser() != "root", "image must run as a non-root user"
assert not torch.cuda.is_available() and "+cpu" in torch.__version__, torch.__version__
print(f"python {sys.version.split()[0]}, torch {torch.__version__}, user {getpass.getuser()}")
' || return
    if [[ -f src/thermodepth/cli.py ]]; then
        in_image thermodepth --help >/dev/null || return
        echo "thermodepth --help: ok"
    else
        echo "thermodepth --help: skipped (src/thermodepth/cli.py not written yet)"
    fi
}

step "install tools" install_tools
step "base image" bash docker/base-image.sh "$base"
step "podman build" podman build "${build_args[@]}" .
podman image inspect --format 'image {{.RepoTags}}: {{.Size}} bytes' "$image"
step "run: python/import/cli" check_runtime
# dvc refuses to work outside a git repository: this proves the image's workspace is usable
step "run: dvc status" in_image sh -c 'dvc status >/dev/null && echo "dvc status: ok"'
# The default CMD's machinery on real work: the first stages, run as the image's user.
if [[ -n "$repro_targets" ]]; then
    # shellcheck disable=SC2086  # a word list of stage names
    step "run: dvc repro $repro_targets" in_image dvc repro --quiet $repro_targets
fi
# A hung test (e.g. a fork()ed worker pool deadlocking) must not hang the smoke: pytest dumps
# every thread's stack after faulthandler_timeout; podman kills any container after test_timeout.
step "run: pytest $pytest_args" in_image sh -c \
    "python -m pytest -q -p no:cacheprovider -o faulthandler_timeout=$((test_timeout / 2)) $pytest_args"

