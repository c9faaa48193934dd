//! COCO instance annotations of a capture: parsing and decoding every mask (RLE, compressed RLE,
//! polygons) never panics, whatever the counts, sizes or coordinates.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(c) = geom::capture::coco::Coco::parse(text, "fuzz/annotations.json") else {
        return;
    };
    for image in &c.images {
        // The capture's images bound the size in use; the fuzzer's claims need not be met.
        if image.width.saturating_mul(image.height) > 1 << 16 {
            continue;
        }
        for category in &c.categories {
            let _ = c.mask(image, category, "fuzz/annotations.json");
        }
    }
});
