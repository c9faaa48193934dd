//! COCO instance masks (what SAM- and YOLO-style exporters write): `images` (id, file_name,
//! width, height), `categories` (id, name) and `annotations` (image_id, category_id,
//! segmentation) where a segmentation is polygons (`[[x0, y0, x1, y1, …], …]`, pixel units) or
//! run-length encoded (`{"size": [h, w], "counts": …}`: counts as numbers, or as the compressed
//! string of pycocotools). RLE runs go down the columns (Fortran order), starting with zeros.

use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
pub struct Coco {
    pub images: Vec<CocoImage>,
    pub categories: Vec<Category>,
    pub annotations: Vec<Annotation>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct CocoImage {
    pub id: u64,
    pub file_name: String,
    pub width: usize,
    pub height: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Category {
    pub id: u64,
    pub name: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Annotation {
    pub image_id: u64,
    pub category_id: u64,
    pub segmentation: Segmentation,
}

/// An annotation as read first: its segmentation checked afterwards, so that a bad one is
/// named by its index and what it lacks (serde's untagged enums say only that nothing matched).
#[derive(Deserialize)]
struct RawAnnotation {
    image_id: u64,
    category_id: u64,
    segmentation: serde_json::Value,
}

#[derive(Deserialize)]
struct RawCoco {
    images: Vec<CocoImage>,
    categories: Vec<Category>,
    annotations: Vec<RawAnnotation>,
}

/// What is wrong with a segmentation that is neither polygons nor an RLE.
fn segmentation_problem(v: &serde_json::Value) -> String {
    use serde_json::Value;
    match v {
        Value::Array(_) => {
            "polygons must be a list of lists of numbers ([[x0, y0, x1, y1, …], …])".into()
        }
        Value::Object(o) => {
            let size_ok = o
                .get("size")
                .and_then(Value::as_array)
                .is_some_and(|s| s.len() == 2 && s.iter().all(|x| x.as_u64().is_some()));
            let counts = o.get("counts");
            let counts_ok = counts.is_some_and(|c| {
                c.is_string()
                    || c.as_array()
                        .is_some_and(|r| r.iter().all(|x| x.as_u64().is_some()))
            });
            let mut what = Vec::new();
            if !size_ok {
                what.push("`size` must be [height, width] (two whole numbers)");
            }
            if !counts_ok {
                what.push("`counts` must be a list of run lengths or a compressed RLE string");
            }
            if what.is_empty() {
                what.push("unreadable");
            }
            format!("RLE: {}", what.join("; "))
        }
        other => format!("a segmentation is polygons or an RLE object, not {other}"),
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum Segmentation {
    Polygons(Vec<Vec<f64>>),
    Rle { size: [usize; 2], counts: Counts },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum Counts {
    Runs(Vec<u64>),
    Compressed(String),
}

impl Coco {
    pub fn parse(text: &str, what: &str) -> Result<Coco> {
        let raw: RawCoco = serde_json::from_str(text).map_err(|e| {
            anyhow!(
                "{what}: not COCO instance annotations (images, categories, annotations with \
                 polygon or RLE segmentations): {e}"
            )
        })?;
        let mut annotations = Vec::with_capacity(raw.annotations.len());
        for (i, a) in raw.annotations.into_iter().enumerate() {
            let segmentation = Segmentation::deserialize(&a.segmentation).map_err(|_| {
                anyhow!(
                    "{what}: annotations[{i}] (image_id {}, category_id {}): {}",
                    a.image_id,
                    a.category_id,
                    segmentation_problem(&a.segmentation)
                )
            })?;
            annotations.push(Annotation {
                image_id: a.image_id,
                category_id: a.category_id,
                segmentation,
            });
        }
        Ok(Coco {
            images: raw.images,
            categories: raw.categories,
            annotations,
        })
    }

    /// The image whose file name has the stem `stem` (any folder, any extension).
    pub fn image(&self, stem: &str) -> Option<&CocoImage> {
        self.images.iter().find(|i| file_stem(&i.file_name) == stem)
    }

    pub fn category(&self, name: &str) -> Option<&Category> {
        self.categories.iter().find(|c| c.name == name)
    }

    /// The union of `category`'s masks on `image` (row-major); None where it has none there.
    pub fn mask(
        &self,
        image: &CocoImage,
        category: &Category,
        what: &str,
    ) -> Result<Option<Vec<bool>>> {
        let (w, h) = (image.width, image.height);
        let mut out: Option<Vec<bool>> = None;
        for (i, a) in self.annotations.iter().enumerate() {
            if a.image_id != image.id || a.category_id != category.id {
                continue;
            }
            let ctx = || format!("{what}: annotations[{i}]");
            let m = match &a.segmentation {
                Segmentation::Polygons(ps) => {
                    let mut m = vec![false; w * h];
                    for p in ps {
                        if p.len() < 6 || p.len() % 2 != 0 || p.iter().any(|x| !x.is_finite()) {
                            bail!("{}: a polygon needs 3 or more finite x, y pairs", ctx());
                        }
                        fill_polygon(p, w, h, &mut m);
                    }
                    m
                }
                Segmentation::Rle { size, counts } => {
                    if *size != [h, w] {
                        bail!(
                            "{}: RLE size {:?} is not the image's [{h}, {w}]",
                            ctx(),
                            size
                        );
                    }
                    let runs = match counts {
                        Counts::Runs(r) => r.clone(),
                        Counts::Compressed(s) => decode_counts(s).with_context(ctx)?,
                    };
                    rle_to_mask(&runs, w, h).with_context(ctx)?
                }
            };
            match &mut out {
                Some(o) => o.iter_mut().zip(&m).for_each(|(a, b)| *a |= b),
                None => out = Some(m),
            }
        }
        Ok(out)
    }
}

pub fn file_stem(path: &str) -> &str {
    let name = path.rsplit('/').next().unwrap_or(path);
    name.rsplit_once('.').map(|(s, _)| s).unwrap_or(name)
}

/// Column-major runs (zeros first) to a row-major mask.
pub fn rle_to_mask(runs: &[u64], w: usize, h: usize) -> Result<Vec<bool>> {
    let total: u64 = runs.iter().sum();
    if total != (w * h) as u64 {
        bail!("RLE counts cover {total} pixels, the image has {}", w * h);
    }
    let mut m = vec![false; w * h];
    let mut k = 0usize;
    for (i, &r) in runs.iter().enumerate() {
        if i % 2 == 1 {
            for j in k..k + r as usize {
                // Column-major index j: row j % h, column j / h.
                m[(j % h) * w + j / h] = true;
            }
        }
        k += r as usize;
    }
    Ok(m)
}

/// A row-major mask as column-major runs, zeros first (COCO's uncompressed RLE).
pub fn mask_to_rle(m: &[bool], w: usize, h: usize) -> Vec<u64> {
    let mut runs = Vec::new();
    let (mut cur, mut n) = (false, 0u64);
    for j in 0..w * h {
        let v = m[(j % h) * w + j / h];
        if v != cur {
            runs.push(n);
            cur = v;
            n = 0;
        }
        n += 1;
    }
    runs.push(n);
    runs
}

/// pycocotools' compressed counts (`rleFrString`): six bits a character from '0', five of
/// value and a continuation bit; from the third count on, each is stored as the difference to
/// the count two before.
pub fn decode_counts(s: &str) -> Result<Vec<u64>> {
    let b = s.as_bytes();
    let mut counts: Vec<i64> = Vec::new();
    let mut p = 0;
    while p < b.len() {
        let (mut x, mut k) = (0i64, 0u32);
        loop {
            let Some(&ch) = b.get(p) else {
                bail!("compressed RLE ends inside a count");
            };
            if !(48..48 + 64).contains(&ch) || k > 12 {
                bail!("compressed RLE: bad character {:?} at {p}", ch as char);
            }
            let c = (ch - 48) as i64;
            x |= (c & 0x1f) << (5 * k);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 {
                    x |= -1i64 << (5 * k);
                }
                break;
            }
        }
        if counts.len() > 2 {
            x += counts[counts.len() - 2];
        }
        if x < 0 {
            bail!("compressed RLE: negative count");
        }
        counts.push(x);
    }
    Ok(counts.into_iter().map(|c| c as u64).collect())
}

/// The inverse of [`decode_counts`] (`rleToString`).
pub fn encode_counts(runs: &[u64]) -> String {
    let mut s = String::new();
    for i in 0..runs.len() {
        let mut x = runs[i] as i64;
        if i > 2 {
            x -= runs[i - 2] as i64;
        }
        loop {
            let mut c = x & 0x1f;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            s.push((c as u8 + 48) as char);
            if !more {
                break;
            }
        }
    }
    s
}

/// Marks the pixels whose centres lie inside polygon `p` (x, y pairs; even-odd rule).
fn fill_polygon(p: &[f64], w: usize, h: usize, m: &mut [bool]) {
    let pts: Vec<(f64, f64)> = p.chunks(2).map(|c| (c[0], c[1])).collect();
    for v in 0..h {
        let y = v as f64 + 0.5;
        let mut xs: Vec<f64> = Vec::new();
        for i in 0..pts.len() {
            let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
            if (a.1 <= y) != (b.1 <= y) {
                xs.push(a.0 + (y - a.1) / (b.1 - a.1) * (b.0 - a.0));
            }
        }
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks(2) {
            let [x0, x1] = pair else { continue };
            let first = (x0 - 0.5).ceil().max(0.0) as usize;
            let last = (x1 - 0.5).ceil().min(w as f64);
            for u in first..last.max(0.0) as usize {
                m[v * w + u] = true;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compressed_counts_round_trip_and_match_pycocotools() {
        for runs in [
            vec![5u64],
            vec![0, 12],
            vec![1, 1, 2, 1, 1, 2, 4],
            vec![300, 2, 70_000, 31, 1],
        ] {
            let s = encode_counts(&runs);
            assert_eq!(decode_counts(&s).unwrap(), runs, "{s}");
        }
        // By hand: small counts are one character each ('0' + count); the fourth is stored as
        // its difference to the second (5 - 2 = 3), and a negative difference sets bit 0x10
        // (counts [9, 1, 1, 0]: 0 - 1 = -1 -> 0x1f -> 'O').
        assert_eq!(decode_counts("3273").unwrap(), vec![3, 2, 7, 5]);
        assert_eq!(encode_counts(&[9, 1, 1, 0]), "911O");
        assert_eq!(decode_counts("911O").unwrap(), vec![9, 1, 1, 0]);
        assert!(decode_counts("3 2").is_err());
    }

    #[test]
    fn rle_runs_go_down_the_columns() {
        let (w, h) = (3, 2);
        // Column-major: (0,0) (1,0) | (0,1) (1,1) | (0,2) (1,2); set (1,0) and (0,1).
        let m = rle_to_mask(&[1, 2, 3], w, h).unwrap();
        assert_eq!(m, vec![false, true, false, true, false, false]);
        assert_eq!(mask_to_rle(&m, w, h), vec![1, 2, 3]);
        assert!(rle_to_mask(&[1, 2], w, h).is_err());
    }

    #[test]
    fn a_polygon_fills_the_pixels_whose_centres_it_contains() {
        let (w, h) = (40, 30);
        let mut m = vec![false; w * h];
        // A right triangle with legs of 20 px: area 200, so about 200 pixel centres.
        fill_polygon(&[5.0, 5.0, 25.0, 5.0, 5.0, 25.0], w, h, &mut m);
        let n = m.iter().filter(|x| **x).count();
        assert!((180..=220).contains(&n), "{n}");
        for v in 0..h {
            for u in 0..w {
                let (x, y) = (u as f64 + 0.5, v as f64 + 0.5);
                let inside = x > 5.0 && y > 5.0 && x + y < 30.0;
                let edge =
                    (x - 5.0).abs() < 1.0 || (y - 5.0).abs() < 1.0 || (x + y - 30.0).abs() < 1.5;
                if !edge {
                    assert_eq!(m[v * w + u], inside, "pixel ({u}, {v})");
                }
            }
        }
    }
}
