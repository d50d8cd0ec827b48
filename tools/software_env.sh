# Sourced by the benchmark scripts: the software adapter unless another is named, and a
# private runtime dir where there is none (Mesa's Vulkan loader warns on every device open).
export COBEVMOE_ADAPTER="${COBEVMOE_ADAPTER:-software}"
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
  export XDG_RUNTIME_DIR="$(mktemp -d)"
  chmod 700 "$XDG_RUNTIME_DIR"
fi
