#!/usr/bin/env bash
# Installs the Debian packages that the C builds and the test tiers need, when they are missing.
# Runs apt-get only as root; otherwise it names what is missing and leaves the rest to the tests,
# which say which tier cannot run and why.
set -eu
# command → Debian package
pkgs=""
need() { command -v "$1" >/dev/null 2>&1 || pkgs="$pkgs $2"; }
need arm-none-eabi-gcc gcc-arm-none-eabi
[ -e /usr/lib/arm-none-eabi/newlib/libc.a ] || [ -e /usr/lib/arm-none-eabi/lib/libc.a ] || pkgs="$pkgs libnewlib-arm-none-eabi"
need qemu-system-arm qemu-system-arm
need clang clang
# the fuzzer and sanitizer runtimes are only a Recommends of clang, which --no-install-recommends skips
if ! command -v clang >/dev/null 2>&1 || [ ! -e "$(clang -print-file-name=libclang_rt.fuzzer-$(uname -m).a)" ]; then
    pkgs="$pkgs libclang-rt-dev"
fi
need stm32flash stm32flash
need socat socat
need systemd-analyze systemd
need chromium chromium          # the browser console's tests (Playwright drives the system Chromium)
[ -z "$pkgs" ] && exit 0
if [ "$(id -u)" != 0 ]; then
    echo "install_deps: missing Debian packages:$pkgs (not root: install them with apt-get)" >&2
    exit 0
fi
echo "install_deps: installing$pkgs"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends $pkgs >/dev/null
