# Sourced by the comparison scripts (not run on its own).
# into FILE CMD...: run CMD with its stdout into FILE, written whole or not at all, so a step that
# failed or was interrupted leaves no file and a rerun (gated on the file) does it again.
into() { local out=$1; shift; "$@" > "$out.tmp" && mv "$out.tmp" "$out"; }
