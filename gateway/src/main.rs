//! `gateway` command-line entry point.

fn main() -> anyhow::Result<()> {
    anyhow::bail!("gateway: no subcommands yet (the demo lands with the gateway issue)")
}
