#!/usr/bin/env bash
# System packages unlight uses, installed only where apt-get is usable as root and the
# package is missing: libllvm19 (Mitsuba's llvm_ad_rgb backend; without it Mitsuba falls back
# to scalar_rgb) chromium (the demo report's browser test) gphoto2 (an independent PTP/IP initiator the tests interoperate with) and gcc-avr + avr-libc (the shutter-box firmware compiles in a test). Never fails the build.
set -u
want=()
have() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
command -v apt-get >/dev/null 2>&1 || exit 0
[ "$(id -u)" = 0 ] || { echo "setup: not root; skipping system packages (libllvm19, chromium)"; exit 0; }
for p in libllvm19 chromium gphoto2 gcc-avr avr-libc; do have "$p" || want+=("$p"); done
[ ${#want[@]} -eq 0 ] && exit 0
echo "setup: installing Debian packages: ${want[*]}"
export DEBIAN_FRONTEND=noninteractive
if ! apt-get install -y -q --no-install-recommends "${want[@]}" >/tmp/unlight-apt.log 2>&1; then
  apt-get update -q >/tmp/unlight-apt.log 2>&1
  apt-get install -y -q --no-install-recommends "${want[@]}" >>/tmp/unlight-apt.log 2>&1 \
    || echo "setup: warning: apt-get could not install ${want[*]} (see /tmp/unlight-apt.log); continuing"
fi
exit 0
