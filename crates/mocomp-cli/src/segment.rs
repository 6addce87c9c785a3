pub fn run(_inputs: &[std::path::PathBuf], _any: bool, _out: &std::path::Path) -> anyhow::Result<()> {
    anyhow::bail!("not yet")
}
