#!/usr/bin/env bash
# Fetch the onnxruntime C/C++ API headers from Debian's libonnxruntime-dev package.
#
#   fetch_ort_headers.sh DEST
#
# Result: DEST/include/onnxruntime/onnxruntime_c_api.h (and the other headers).
#
# Debian 13 ("trixie") ships libonnxruntime-dev 1.21. Older Debian releases do not
# list it, so this script runs apt-get with a private state (its own sources list,
# package lists, cache and an empty dpkg status, all under DEST) pointed at suite
# "trixie" of the Debian mirror this machine's apt is already configured with. The
# host's apt state is never touched and nothing is installed: the .deb is only
# unpacked with `dpkg -x`.
#
# The CMake build calls this only when neither ORT_INCLUDE_DIR nor a system
# /usr/include/onnxruntime provides the headers.
set -euo pipefail

SUITE="${ORT_HEADERS_SUITE:-trixie}"
PACKAGE="libonnxruntime-dev"

die() { echo "fetch_ort_headers: $*" >&2; exit 1; }

[ $# -eq 1 ] || die "usage: fetch_ort_headers.sh DEST"
DEST="$1"
mkdir -p "$DEST"
DEST="$(cd "$DEST" && pwd)"

if [ -f "$DEST/include/onnxruntime/onnxruntime_c_api.h" ]; then
    echo "fetch_ort_headers: headers already present in $DEST/include/onnxruntime"
    exit 0
fi

command -v apt-get >/dev/null || die "apt-get not found; set ORT_INCLUDE_DIR to a directory holding onnxruntime_c_api.h"
command -v dpkg >/dev/null || die "dpkg not found; set ORT_INCLUDE_DIR to a directory holding onnxruntime_c_api.h"

# --- Find the Debian mirror URI and its keyring in the host's apt configuration. ---
# A "main archive" entry is a deb entry whose URI path ends in /debian (not
# /debian-security) and that lists a suite without a dash (bookworm, not
# bookworm-updates). deb822 files (*.sources) and one-line files (*.list) are both read.
MIRROR=""
KEYRING=""

parse_deb822() {  # prints "URI<TAB>KEYRING" for each matching stanza
    awk '
        function flush() {
            if (enabled && types ~ /(^| )deb( |$)/ && uris != "" && suites != "") {
                n = split(suites, s, " "); ok = 0
                for (i = 1; i <= n; i++) if (s[i] !~ /-/) ok = 1
                m = split(uris, u, " ")
                for (i = 1; ok && i <= m; i++) {
                    path = u[i]; sub(/\/+$/, "", path)
                    if (path ~ /\/debian$/) printf "%s\t%s\n", path, signed
                }
            }
            types = ""; uris = ""; suites = ""; signed = ""; enabled = 1
        }
        BEGIN { enabled = 1 }
        /^[ \t]*#/ { next }
        /^[ \t]*$/ { flush(); next }
        /^[ \t]/ { next }  # continuation line of a multi-line field
        {
            key = tolower($0); sub(/:.*/, "", key)
            val = $0; sub(/^[^:]*:[ \t]*/, "", val); sub(/[ \t]+$/, "", val)
            if (key == "types") types = val
            else if (key == "uris") uris = val
            else if (key == "suites") suites = val
            else if (key == "signed-by") signed = val
            else if (key == "enabled" && tolower(val) == "no") enabled = 0
        }
        END { flush() }
    ' "$1"
}

parse_one_line() {  # prints "URI<TAB>KEYRING" for each matching line
    awk '
        /^[ \t]*deb[ \t]/ {
            signed = ""; i = 2
            if ($2 ~ /^\[/) {
                opts = ""
                for (; i <= NF; i++) { opts = opts " " $i; if ($i ~ /\]$/) { i++; break } }
                if (match(opts, /signed-by=[^] ]+/)) signed = substr(opts, RSTART + 10, RLENGTH - 10)
            }
            uri = $i; suite = $(i + 1); sub(/\/+$/, "", uri)
            if (uri ~ /\/debian$/ && suite !~ /-/) printf "%s\t%s\n", uri, signed
        }
    ' "$1"
}

candidates=""
for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] && candidates+="$(parse_deb822 "$f")"$'\n'
done
for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -f "$f" ] && candidates+="$(parse_one_line "$f")"$'\n'
done
first="$(printf '%s' "$candidates" | awk 'NF && !done { print; done = 1 }')"
[ -n "$first" ] || die "no Debian main-archive entry found in /etc/apt sources; set ORT_INCLUDE_DIR to a directory holding onnxruntime_c_api.h"
MIRROR="${first%%$'\t'*}"
KEYRING="${first#*$'\t'}"
if [ -z "$KEYRING" ] || [ ! -f "$KEYRING" ]; then
    KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
fi
[ -f "$KEYRING" ] || die "Debian archive keyring $KEYRING not found"

# --- Private apt state under DEST. ---
APT_DIR="$DEST/apt"
rm -rf "$APT_DIR"
mkdir -p "$APT_DIR/lists/partial" "$APT_DIR/cache/archives/partial" "$APT_DIR/sources.list.d" \
         "$APT_DIR/preferences.d" "$APT_DIR/deb"
printf 'deb [signed-by=%s] %s %s main\n' "$KEYRING" "$MIRROR" "$SUITE" > "$APT_DIR/sources.list"
: > "$APT_DIR/status"

APT_OPTS=(
    -o "Dir::Etc::SourceList=$APT_DIR/sources.list"
    -o "Dir::Etc::SourceParts=$APT_DIR/sources.list.d"
    -o "Dir::Etc::Preferences=$APT_DIR/preferences"
    -o "Dir::Etc::PreferencesParts=$APT_DIR/preferences.d"
    -o "Dir::State::Lists=$APT_DIR/lists"
    -o "Dir::State::Status=$APT_DIR/status"
    -o "Dir::Cache=$APT_DIR/cache"
    -o "Acquire::Check-Valid-Until=false"
    -o "Acquire::Languages=none"
    -o "APT::Sandbox::User=root"
    -o "Debug::NoLocking=true"
    -q
)

echo "fetch_ort_headers: downloading $PACKAGE from suite $SUITE of the configured Debian mirror"
apt-get "${APT_OPTS[@]}" update >&2 || die "apt-get update (private state, suite $SUITE) failed"
(cd "$APT_DIR/deb" && apt-get "${APT_OPTS[@]}" download "$PACKAGE" >&2) \
    || die "apt-get download $PACKAGE failed"

deb=""
for f in "$APT_DIR"/deb/"$PACKAGE"_*.deb; do
    [ -f "$f" ] && deb="$f" && break
done
[ -n "$deb" ] || die "no $PACKAGE .deb was downloaded"

EXTRACT="$APT_DIR/extract"
dpkg -x "$deb" "$EXTRACT"
[ -f "$EXTRACT/usr/include/onnxruntime/onnxruntime_c_api.h" ] \
    || die "$deb does not contain usr/include/onnxruntime/onnxruntime_c_api.h"

mkdir -p "$DEST/include"
rm -rf "$DEST/include/onnxruntime"
cp -r "$EXTRACT/usr/include/onnxruntime" "$DEST/include/onnxruntime"
rm -rf "$APT_DIR"
echo "fetch_ort_headers: headers from $(basename "$deb") in $DEST/include/onnxruntime"
