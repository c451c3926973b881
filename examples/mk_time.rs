use sonocal::gpu::markers::MarkerKernel;
fn main() {
    let ctx = sonocal::gpu::GpuContext::new().unwrap();
    let k = MarkerKernel::new(&ctx).unwrap();
    let ds = sonocal::bench::fixture(1);
    let imgs: Vec<_> = ds
        .frames
        .iter()
        .map(|f| sonocal::io::dataset::load_frame(&ds, f).unwrap())
        .collect();
    let refs: Vec<&sonocal::GrayImage> = imgs.iter().map(|a| a.as_ref()).collect();
    let p = sonocal::detect::markers::MarkerParams::new(1.0, ds.meta.image.mm_per_px, 4);
    k.detect(&ctx, &refs, &p).unwrap();
    for _ in 0..3 {
        let t = std::time::Instant::now();
        k.detect(&ctx, &refs, &p).unwrap();
        println!("{:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    }
}
