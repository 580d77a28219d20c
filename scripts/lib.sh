# Shared by the set-up scripts: `up_to_date STAMP WANT LOCK` exits the calling script when
# STAMP already holds WANT (nothing to do); otherwise it takes LOCK (one set-up at a time,
# e.g. tests starting together) and checks again, returning to do the work.
up_to_date() {
  local stamp="$1" want="$2" lock="$3"
  [ "$(cat "$stamp" 2>/dev/null || true)" = "$want" ] && exit 0
  mkdir -p "$(dirname "$lock")"
  exec 9>"$lock"
  flock 9
  [ "$(cat "$stamp" 2>/dev/null || true)" = "$want" ] && exit 0
  return 0
}
