//! Writes the procedural image pairs of the DISK and LightGlue fixtures as PNG files
//! (`pair<i>_0.png`, `pair<i>_1.png`) for `scripts/reference_lightglue.py`.
//!
//!     cargo run --release --example fixture_images -- /tmp/fixture-images

#[allow(dead_code)]
#[path = "../tests/common/images.rs"]
mod images;

fn main() -> anyhow::Result<()> {
    let dir = std::path::PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "fixture-images".into()),
    );
    std::fs::create_dir_all(&dir)?;
    for (i, (a, b, _)) in images::fixture_pairs().iter().enumerate() {
        images::save_png(a, &dir.join(format!("pair{i}_0.png")));
        images::save_png(b, &dir.join(format!("pair{i}_1.png")));
    }
    println!("{}", dir.display());
    Ok(())
}
