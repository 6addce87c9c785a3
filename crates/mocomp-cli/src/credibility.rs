pub fn run(_seeds: u64, _seg: mocomp_experiment::SegmenterConfig, _out: &std::path::Path) -> anyhow::Result<()> {
    anyhow::bail!("not yet")
}
