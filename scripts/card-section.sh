# Sourced by the scripts that write model cards (models/<shape>/README.md).
#
#   replace_section CARD "## Heading" < BODY
#
# Drops the card's section under that heading (up to the next `## ` heading
# or the end) and appends the heading and BODY at the end, so each script
# rewrites only its own section and running them again in any order leaves
# one copy of each.
replace_section() {
  local card=$1 heading=$2 kept
  kept=$(awk -v h="$heading" '/^## /{skip = ($0 == h)} !skip' "$card")
  printf '%s\n\n%s\n\n%s\n' "$kept" "$heading" "$(cat)" > "$card.tmp" && mv "$card.tmp" "$card"
}
