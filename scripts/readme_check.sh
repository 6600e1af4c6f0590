#!/usr/bin/env bash
# Run every shell block of README.md, top to bottom, in a fresh temporary clone with .venv; fail on the first
# command that exits non-zero. Python snippets are run by tests/test_readme.py instead.
#
# Usage: bash scripts/readme_check.sh                          # toy sizes (minutes)
#        README_CHECK_SIZE=full bash scripts/readme_check.sh   # every command as written (hours)
#
#   README_CHECK_SIZE  toy (default) | full. toy caps the size options of each command (scripts/readme_blocks.py,
#                      TOY*): datagen --runs <= 32, --steps <= 20, --plants <= 4; train --steps / 25; distill
#                      --steps / 100 (and --pool 64, batch 16, one 2-step teacher sample); sample --steps <= 10, --limit <= 64,
#                      --count <= 16; eval report --episodes <= 2, --plants 1, --T <= 10, --samples 1,
#                      --offline-windows <= 16; eval bench --quick; demo --quick; plant_switch and random_family
#                      at 1-2 plants x 2 episodes, training steps / 25; cartpole --timesteps <= 2000,
#                      --episodes <= 2; scripts/test.sh runs only tests/test_schema.py (the whole suite is CI's job).
#   README_CHECK_VENV  a virtual environment whose packages the clone's .venv reuses through a .pth file, so the
#                      check needs no download of torch (default: this checkout's .venv; empty: scripts/setup.sh
#                      installs everything into the clone's own .venv).
#   README_CHECK_LOG   the log (default: data/readme_check.log of this checkout).
#   README_CHECK_JSON  the result as JSON (default: data/readme_check.json of this checkout; commit it: README's
#                      "last README check" line is rendered from it by `python -m eval render`). Per command: its
#                      README line, the command as README writes it and as run, exit code and seconds, or why skipped.
#   README_CHECK_KEEP  1: keep the temporary clone (its path is printed).
#
# The clone is of the committed HEAD (uncommitted changes are not checked). A line holding "..." is a synopsis
# and is skipped, and so is a block after "<!-- readme-check: skip: why -->"; both are listed in the log.
set -uo pipefail
# the whole script is one function, read before it runs: editing this file during a check cannot change it
main() {
src="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
size="${README_CHECK_SIZE:-toy}"
venv="${README_CHECK_VENV-$src/.venv}"
log="${README_CHECK_LOG:-$src/data/readme_check.log}"
json="${README_CHECK_JSON:-$src/data/readme_check.json}"
case "$size" in toy|full) ;; *) echo "error: README_CHECK_SIZE must be toy or full, got '$size'" >&2; exit 2 ;; esac
tmp="$(mktemp -d "${TMPDIR:-/tmp}/readme_check.XXXXXX")"
[ "${README_CHECK_KEEP:-0}" = 1 ] || trap 'rm -rf "$tmp"' EXIT
clone="$tmp/clone"
git clone -q "$src" "$clone" || { echo "error: cannot clone $src" >&2; exit 1; }
commit="$(git -C "$clone" rev-parse --short HEAD)"
if [ -n "$venv" ]; then
    [ -x "$venv/bin/python" ] || { echo "error: README_CHECK_VENV=$venv has no bin/python" >&2; exit 2; }
    python3 -m venv "$clone/.venv"
    site_ref="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    site_new="$("$clone/.venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    echo "$site_ref" > "$site_new/_readme_check_reuse.pth"
fi

runner="$tmp/run.sh"
{
    echo 'set -uo pipefail'
    echo 'export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"'
    echo 'step() {  # step LINE COMMAND README_TEXT: run COMMAND in this shell (exports persist), log its time and exit code'
    echo '    local t0=$SECONDS; echo "--- README line $1: $2" >&2'
    echo '    eval "$2"; local rc=$?'
    echo '    printf "%-4s %5ss  README line %s: %s\n" "$([ $rc = 0 ] && echo ok || echo FAIL)" "$((SECONDS - t0))" "$1" "$2" >> "$STEPS"'
    echo '    printf "%s\t%s\t%s\t%s\t%s\n" "$rc" "$((SECONDS - t0))" "$1" "$2" "$3" >> "$STEPS_TSV"'
    echo '    if [ $rc != 0 ]; then echo "exit code $rc" >> "$STEPS"; exit $rc; fi'
    echo '    if [ -f .venv/bin/activate ]; then source .venv/bin/activate; fi'
    echo '}'
    echo 'skipped() { printf "%-4s %5s   README line %s: %s (%s)\n" skip - "$1" "$2" "$3" >> "$STEPS";'
    echo '            printf "skip\t\t%s\t\t%s\t%s\n" "$1" "$2" "$3" >> "$STEPS_TSV"; }'
    echo 'if [ -f .venv/bin/activate ]; then source .venv/bin/activate; fi'
} > "$runner"
python3 "$src/scripts/readme_blocks.py" "$clone/README.md" --size "$size" --bash >> "$runner" || exit 1

export STEPS="$tmp/steps.log" STEPS_TSV="$tmp/steps.tsv"
: > "$STEPS"; : > "$STEPS_TSV"
start=$SECONDS
(cd "$clone" && nice -n 10 bash "$runner") > "$tmp/output.log" 2>&1
rc=$?
mkdir -p "$(dirname "$log")"
{
    echo "# bash scripts/readme_check.sh: README.md of commit $commit, README_CHECK_SIZE=$size, $(date -u +%Y-%m-%dT%H:%MZ), $((SECONDS - start)) s"
    echo "# machine: $(nproc) cores, $(uname -sm); venv reused from: ${venv:-none (installed by scripts/setup.sh)}"
    cat "$STEPS"
    if [ $rc = 0 ] && ! grep -q '^ok' "$STEPS"; then rc=1; echo "RESULT: FAIL (no command ran)"
    elif [ $rc = 0 ]; then
        echo "RESULT: pass ($(grep -c '^ok' "$STEPS") commands ok, $(grep -c '^skip' "$STEPS") skipped, 0 failed)"
    else
        echo "RESULT: FAIL (exit code $rc); the last 40 lines of its output:"
        tail -n 40 "$tmp/output.log" | sed 's/^/    /'
    fi
} > "$log"
cat "$log"
python3 "$src/scripts/readme_blocks.py" --result "$STEPS_TSV" --commit "$(git -C "$clone" rev-parse HEAD)" \
    --size "$size" --seconds "$((SECONDS - start))" --exit-code "$rc" --venv "${venv:-}" \
    --planned "$(grep -c '^step \|^skipped ' "$runner")" --out "$json" || rc=1
[ "${README_CHECK_KEEP:-0}" = 1 ] && echo "clone kept in $clone"
exit $rc
}
main "$@"
exit $?
