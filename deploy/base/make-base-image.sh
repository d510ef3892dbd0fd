#!/usr/bin/env bash
# Builds a local Debian bookworm base image without any image registry:
#   debootstrap --variant=minbase  ->  a root file system in a temporary folder
#   tar | docker import            ->  IMAGE (default policystop/base:bookworm)
# The mirror is read from this machine's own apt sources, so it works wherever `apt-get` works.
# Idempotent: does nothing when IMAGE already exists (pass --force to rebuild).
#
# Environment: POLICYSTOP_BASE_IMAGE (image name), DEBIAN_MIRROR / DEBIAN_SECURITY_MIRROR
# (override the mirrors found in the apt sources), DEBIAN_SUITE (default bookworm).
set -euo pipefail

IMAGE="${POLICYSTOP_BASE_IMAGE:-policystop/base:bookworm}"
SUITE="${DEBIAN_SUITE:-bookworm}"
FORCE=0
[ "${1:-}" = "--force" ] && FORCE=1

log() { printf '\033[1m[make-base-image]\033[0m %s\n' "$*" >&2; }
SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"

if [ "$FORCE" = 0 ] && docker image inspect "$IMAGE" >/dev/null 2>&1; then
  log "$IMAGE exists; nothing to do (--force rebuilds it)"
  exit 0
fi

if ! command -v debootstrap >/dev/null 2>&1; then
  log "installing debootstrap"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq debootstrap >/dev/null
fi

# First URI of an enabled apt source (deb822 *.sources or one-line *.list) that serves SUITE.
# $1 = the suite to look for (bookworm, bookworm-security).
find_mirror() {
  local want="$1" f
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    awk -v want="$want" '
      function flush() { if (deb && uri != "" && (" " suites " ") ~ (" " want " ")) { print uri; found=1; exit } }
      /^[[:space:]]*$/ { flush(); deb=0; uri=""; suites=""; next }
      /^[[:space:]]*#/ { next }
      tolower($1) == "types:" { deb = ($0 ~ /[[:space:]]deb([[:space:]]|$)/) }
      tolower($1) == "uris:" { uri = $2 }
      tolower($1) == "suites:" { $1 = ""; suites = $0 }
      tolower($1) == "enabled:" && tolower($2) == "no" { deb = 0 }
      END { if (!found) flush() }' "$f" | head -n1
  done
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -f "$f" ] || continue
    awk -v want="$want" '$1 == "deb" { i = 2; if ($2 ~ /^\[/) { while ($i !~ /\]$/) i++; i++ }
                                       if ($(i+1) == want) { print $i; exit } }' "$f"
  done
}

MIRROR="${DEBIAN_MIRROR:-$(find_mirror "$SUITE" | head -n1)}"
SECURITY="${DEBIAN_SECURITY_MIRROR:-$(find_mirror "$SUITE-security" | head -n1)}"
[ -n "$MIRROR" ] || { log "no apt source for '$SUITE' found; set DEBIAN_MIRROR"; exit 1; }
log "mirror: $MIRROR${SECURITY:+ (security: $SECURITY)}"

ROOTFS="$(mktemp -d "${TMPDIR:-/var/tmp}/policystop-rootfs.XXXXXX")"
trap '$SUDO rm -rf --one-file-system "$ROOTFS"' EXIT

start=$(date +%s)
log "debootstrap --variant=minbase $SUITE (about 30 s on a fast mirror)"
$SUDO debootstrap --variant=minbase --arch=amd64 "$SUITE" "$ROOTFS" "$MIRROR" \
  > "$ROOTFS.log" 2>&1 || { tail -n 30 "$ROOTFS.log" >&2; exit 1; }
rm -f "$ROOTFS.log"

# apt inside the image: the same mirrors as this machine, the updates and security suites included.
$SUDO rm -f "$ROOTFS/etc/apt/sources.list"
{
  printf 'Types: deb\nURIs: %s\nSuites: %s %s-updates\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
    "$MIRROR" "$SUITE" "$SUITE"
  if [ -n "$SECURITY" ]; then
    printf '\nTypes: deb\nURIs: %s\nSuites: %s-security\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
      "$SECURITY" "$SUITE"
  fi
} | $SUDO tee "$ROOTFS/etc/apt/sources.list.d/debian.sources" >/dev/null

# What the official debian:*-slim images do: no recommends, no docs/man pages/locales from later
# installs, no apt caches in layers.
$SUDO tee "$ROOTFS/etc/apt/apt.conf.d/90policystop" >/dev/null <<'APT'
APT::Install-Recommends "false";
APT::Install-Suggests "false";
Acquire::Languages "none";
APT
# A snapshot-dated mirror would fail apt's Valid-Until check; the host accepts it, so does the image.
if grep -rqs 'Check-Valid-Until "false"' /etc/apt/apt.conf.d/; then
  echo 'Acquire::Check-Valid-Until "false";' | $SUDO tee -a "$ROOTFS/etc/apt/apt.conf.d/90policystop" >/dev/null
fi
$SUDO tee "$ROOTFS/etc/dpkg/dpkg.cfg.d/90policystop-slim" >/dev/null <<'DPKG'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
DPKG
$SUDO chroot "$ROOTFS" apt-get clean
$SUDO find "$ROOTFS/usr/share/doc" -mindepth 2 ! -name copyright ! -type d -delete 2>/dev/null || true
$SUDO rm -rf "$ROOTFS"/usr/share/man/* "$ROOTFS"/usr/share/info/* "$ROOTFS"/var/lib/apt/lists/* \
  "$ROOTFS"/var/cache/apt/*.bin "$ROOTFS"/var/log/*.log "$ROOTFS"/var/log/apt/* "$ROOTFS"/tmp/*
$SUDO find "$ROOTFS/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} + 2>/dev/null || true
: | $SUDO tee "$ROOTFS/etc/machine-id" >/dev/null
$SUDO rm -f "$ROOTFS/etc/hostname" "$ROOTFS/etc/resolv.conf"

log "docker import -> $IMAGE"
$SUDO tar --numeric-owner --xattrs -C "$ROOTFS" -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["bash"]' \
  --message "debootstrap --variant=minbase $SUITE $MIRROR" \
  - "$IMAGE" >/dev/null
log "built $IMAGE in $(( $(date +%s) - start )) s: $(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}')"
