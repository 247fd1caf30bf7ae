//! The classical baseline: mutual nearest neighbour on descriptors, with Lowe's ratio test.

use candle_core::{Device, Tensor};

use super::{Entry, Matcher, MatcherOptions};
use crate::error::{Error, Result};
use crate::types::{Features, Matches};

/// The registry's entry: `nn`, on any descriptors, with `--ratio`.
pub const ENTRY: Entry = Entry {
    name: "nn",
    about: "mutual nearest neighbour (with Lowe's ratio test if a ratio is given)",
    features: None,
    load: |o: &MatcherOptions| {
        o.refuse("nn", &["ratio"])?;
        Ok(Box::new(Nn { ratio: o.ratio }))
    },
};

/// Mutual nearest neighbour, optionally with Lowe's ratio test.
#[derive(Debug, Clone, Copy, Default)]
pub struct Nn {
    pub ratio: Option<f32>,
}

impl Matcher for Nn {
    fn match_features(&self, f0: &Features, f1: &Features) -> Result<Matches> {
        // The descriptor products are one f32 (n x m) matrix.
        super::check_match_size(f0.len(), f1.len(), 4, "nn")?;
        mutual_nn(f0, f1, self.ratio)
    }

    fn fingerprint(&self) -> String {
        format!("nn ratio {:?}", self.ratio)
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

/// Mutual nearest neighbours by L2 distance; with `ratio`, a match also needs
/// `d(best) < ratio * d(second best)` among image 1's descriptors (the test from image 0's side,
/// as hloc's matcher does; the mutual check in the other direction has no ratio). Match
/// confidence is the cosine similarity of the pair.
pub fn mutual_nn(f0: &Features, f1: &Features, ratio: Option<f32>) -> Result<Matches> {
    f0.validate("image 0 features")?;
    f1.validate("image 1 features")?;
    if f0.descriptor_dim != f1.descriptor_dim {
        return Err(Error::InvalidInput(format!(
            "descriptor sizes differ: {} and {}",
            f0.descriptor_dim, f1.descriptor_dim
        )));
    }
    let (n, m) = (f0.len(), f1.len());
    if n == 0 || m == 0 {
        return Ok(Matches::empty(n, m));
    }
    let dev = Device::Cpu;
    let t = |f: &Features| Tensor::from_slice(&f.descriptors, (f.len(), f.descriptor_dim), &dev);
    let (d0, d1) = (t(f0)?, t(f1)?);
    let sq = |d: &Tensor| -> Result<Vec<f32>> { Ok(d.sqr()?.sum(1)?.to_vec1()?) };
    let (s0, s1) = (sq(&d0)?, sq(&d1)?);
    let dots: Vec<f32> = d0.matmul(&d1.t()?)?.flatten_all()?.to_vec1()?;
    let dist = |i: usize, j: usize| (s0[i] + s1[j] - 2.0 * dots[i * m + j]).max(0.0).sqrt();
    let best = |len: usize, other: usize, d: &dyn Fn(usize, usize) -> f32| {
        (0..len)
            .map(|i| {
                let (mut b, mut bd, mut sd) = (0usize, f32::INFINITY, f32::INFINITY);
                for j in 0..other {
                    let v = d(i, j);
                    if v < bd {
                        sd = bd;
                        bd = v;
                        b = j;
                    } else if v < sd {
                        sd = v;
                    }
                }
                let pass = ratio.is_none_or(|r| bd < r * sd);
                (b, pass)
            })
            .collect::<Vec<_>>()
    };
    let b0 = best(n, m, &dist);
    let b1 = best(m, n, &|j, i| dist(i, j));
    // (b1's ratio flags are not used: the ratio test is one-sided.)
    let mut out = Matches::empty(n, m);
    for (i, &(j, ok)) in b0.iter().enumerate() {
        if ok && b1[j].0 == i {
            let s0n = s0[i].sqrt().max(1e-12);
            let s1n = s1[j].sqrt().max(1e-12);
            let c = dots[i * m + j] / (s0n * s1n);
            out.insert(i, j, c);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feats(desc: &[[f32; 2]]) -> Features {
        Features {
            keypoints: desc.iter().map(|_| [0.0, 0.0]).collect(),
            scores: vec![1.0; desc.len()],
            descriptors: desc.iter().flatten().copied().collect(),
            descriptor_dim: 2,
            image_size: (10, 10),
        }
    }

    #[test]
    fn mutual_and_ratio() {
        let a = feats(&[[1.0, 0.0], [0.0, 1.0], [0.7, 0.7]]);
        let b = feats(&[[0.0, 1.0], [0.98, 0.2], [0.96, 0.28]]);
        let m = mutual_nn(&a, &b, None).unwrap();
        // a0 -> b1 (mutual), a1 -> b0 (mutual); a2's nearest is b2, whose nearest is a0: not
        // mutual.
        assert_eq!(m.matches0, vec![Some(1), Some(0), None]);
        // With a strict ratio, a0's two nearest (b1, b2) are too close to each other.
        let r = mutual_nn(&a, &b, Some(0.5)).unwrap();
        assert_eq!(r.matches0[0], None);
        assert_eq!(r.matches0[1], Some(0));
    }
}
