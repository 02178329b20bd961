#!/usr/bin/env bash
# Installs what tests/test_label_browser.py needs, only if it is missing:
#   - Debian's chromium (/usr/bin/chromium), the browser playwright drives. Never
#     `playwright install`: that downloads browsers from the network.
#   - the playwright Python package (normally already in the venv from pyproject's
#     `web` extra; installed here only if an older venv lacks it).
# Idempotent and quiet: when everything is there it does nothing and prints nothing.
# It never fails the build; if something cannot be installed it says why on stderr and
# the browser test skips with that reason (or fails, where CI / LABEL_BROWSER_REQUIRED=1
# says the browser is required).
set -u
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"

note() { echo "browser_deps: $*" >&2; }

have_chromium() {
  local c
  for c in "${CHROMIUM:-}" /usr/bin/chromium "$(command -v chromium 2>/dev/null)"; do
    [ -n "$c" ] && [ -f "$c" ] && [ -x "$c" ] && return 0
  done
  return 1
}

install_chromium() {
  local sudo=""
  if ! command -v apt-get >/dev/null 2>&1; then
    note "chromium is missing and there is no apt-get here; install Chromium and set CHROMIUM=/path/to/it"
    return
  fi
  if [ "$(id -u)" != 0 ]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
      sudo="sudo -n"
    else
      note "chromium is missing and this is not root (and no password-less sudo): run 'apt-get install chromium' as root"
      return
    fi
  fi
  local log
  log="$(mktemp -t browser_deps.XXXXXX.log)"
  if { $sudo apt-get update -qq &&
       DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends \
         chromium fonts-liberation; } >"$log" 2>&1; then
    rm -f "$log"
  else
    note "apt-get install chromium failed; see $log"
  fi
}

have_chromium || install_chromium

if [ -x "$VENV/bin/python" ] && ! "$VENV/bin/python" -c "import playwright.sync_api" 2>/dev/null; then
  "$VENV/bin/pip" install -q "playwright>=1.40" >/dev/null 2>&1 ||
    note "pip install playwright failed (offline?); pip install -e '.[web]' when you can"
fi
exit 0
