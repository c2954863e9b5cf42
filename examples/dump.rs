use effloc::preprocess::*;
use effloc::decode::ImageLimits;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (env, _) = effloc::runtime::init(None).unwrap();
    let e = effloc::model::Engine::load(&env, std::path::Path::new(&args[1]), effloc::model::EngineOptions{intra_threads:1, spinning:false}).unwrap();
    let p = Preprocessor::new(e.spec(), ImageLimits{max_pixels: 1<<30, min_side: 1});
    let bytes = std::fs::read(&args[2]).unwrap();
    let mut out = vec![0f32; p.output_len()];
    p.prepare(&bytes, &mut out).unwrap();
    let raw: Vec<u8> = out.iter().flat_map(|f| f.to_le_bytes()).collect();
    std::fs::write(&args[3], raw).unwrap();
}
