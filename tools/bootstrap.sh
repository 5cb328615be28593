#!/usr/bin/env bash
# Set up everything this project needs on a fresh Debian/Ubuntu machine, then run the demo or the tests.
#   bash tools/bootstrap.sh demo    install, then render the virtual booth and run the demo
#   bash tools/bootstrap.sh test    install, then lint and run the test suite
#   bash tools/bootstrap.sh refresh-constraints
#                                   resolve the newest versions pyproject.toml allows in a scratch
#                                   environment and write them to constraints.txt (then run `test`)
# Python packages are installed at the versions constraints.txt pins: the ones the tests passed with.
# System packages are installed with apt-get when running as root (or with passwordless sudo);
# otherwise the script stops and prints the one command an administrator has to run.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${BOOTH_VENV:-$ROOT/.venv}"
DEMO_DIR="${BOOTH_DEMO_DIR:-$ROOT/demo-data}"
CONSTRAINTS="$ROOT/constraints.txt"
APT_PACKAGES=(libusb-1.0-0 chromium)   # pyrealsense2 loads the system libusb-1.0 at import; browser tests drive chromium

say() { printf '\033[1m==> %s\033[0m\n' "$*" >&2; }

missing_apt_packages() {
  local missing=()
  for package in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q "install ok installed" || missing+=("$package")
  done
  echo "${missing[@]:-}"
}

install_system_packages() {
  local missing
  missing="$(missing_apt_packages)"
  [ -z "$missing" ] && return 0
  if ! command -v apt-get >/dev/null; then
    say "please install the system packages: $missing (this script knows apt-get only)"; exit 1
  fi
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    if sudo -n true 2>/dev/null; then sudo="sudo"; else
      say "system packages missing: $missing"
      say "ask an administrator to run:  sudo apt-get update && sudo apt-get install -y $missing"
      say "then run this command again."
      exit 1
    fi
  fi
  say "installing system packages: $missing"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq $missing >/dev/null
}

find_python() {
  for candidate in python3.12 python3.11 python3; do
    if command -v "$candidate" >/dev/null && "$candidate" -c \
      'import sys; sys.exit(0 if (3, 11) <= sys.version_info[:2] <= (3, 12) else 1)' 2>/dev/null; then
      echo "$candidate"; return 0
    fi
  done
  say "Python 3.11 or 3.12 is required (found: $(python3 --version 2>&1 || echo none))"; exit 1
}

install_python_packages() {
  # the stamp names what was installed from: a change to either file reinstalls
  local stamp="$VENV/.installed-$(cat "$ROOT/pyproject.toml" "$CONSTRAINTS" | sha256sum | cut -c1-16)"
  if [ ! -x "$VENV/bin/python" ]; then
    say "creating the virtual environment in $VENV"
    "$(find_python)" -m venv "$VENV"
  fi
  if [ ! -f "$stamp" ]; then
    say "installing the project and its dependencies at the tested versions (first run: a few minutes)"
    "$VENV/bin/python" -m pip install -q --upgrade -c "$CONSTRAINTS" pip
    "$VENV/bin/python" -m pip install -q -c "$CONSTRAINTS" -e "$ROOT[dev]"
    rm -f "$VENV"/.installed-* && touch "$stamp"
  fi
}

refresh_constraints() {
  local scratch
  scratch="$(mktemp -d)"
  trap 'rm -rf "$scratch"' EXIT
  say "resolving the newest versions pyproject.toml allows, in a scratch environment"
  "$(find_python)" -m venv "$scratch/venv"
  "$scratch/venv/bin/python" -m pip install -q --upgrade pip
  "$scratch/venv/bin/python" -m pip install -q "$ROOT[dev]"
  {
    echo "# The versions the tests passed with; tools/bootstrap.sh (the README's commands and CI) installs"
    echo "# them with \`pip install -c constraints.txt\`. Written by \`bash tools/bootstrap.sh refresh-constraints\`"
    echo "# ($("$scratch/venv/bin/python" -c 'import platform; print("Python", platform.python_version(), platform.machine())'));"
    echo "# run \`bash tools/bootstrap.sh test\` on the result before committing it."
    "$scratch/venv/bin/python" -m pip freeze --all --exclude booth-calibration
  } > "$CONSTRAINTS.new"
  mv "$CONSTRAINTS.new" "$CONSTRAINTS"
  say "wrote $CONSTRAINTS; now run: bash tools/bootstrap.sh test"
}

run_demo() {
  say "starting the demo: the standard virtual booth's recordings served as a booth (first run renders them)"
  exec "$VENV/bin/booth" demo --data "$DEMO_DIR"
}

run_tests() {
  cd "$ROOT"
  say "lint (ruff)"
  "$VENV/bin/ruff" check .
  say "tests (pytest)"
  "$VENV/bin/python" -m pytest "$@"
}

main() {
  local command="${1:-}"; shift || true
  case "$command" in
    demo) install_system_packages; install_python_packages; run_demo ;;
    test) install_system_packages; install_python_packages; run_tests "$@" ;;
    refresh-constraints) refresh_constraints ;;
    *) echo "usage: bash tools/bootstrap.sh demo|test [pytest arguments]|refresh-constraints" >&2; exit 2 ;;
  esac
}

main "$@"
