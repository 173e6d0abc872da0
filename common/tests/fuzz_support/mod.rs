//! What the seeded fuzz tests share: a small deterministic generator, the
//! iteration count (`PARAVOL_FUZZ_ITERS` overrides every test's default),
//! and byte mutations of valid inputs.
//!
//! Invariant: a failure names its seed, and a seed replays the same input.
#![allow(dead_code)]

/// splitmix64: deterministic, seedable, no dependencies.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    /// The next 64 random bits.
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut x = self.0;
        x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        x ^ (x >> 31)
    }

    /// A number in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 { 0 } else { self.next() % n }
    }

    /// Random bytes.
    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }

    /// One of the items.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len() as u64) as usize]
    }
}

/// The number of iterations: `PARAVOL_FUZZ_ITERS` if set, else `default`.
pub fn iterations(default: usize) -> usize {
    std::env::var("PARAVOL_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A seed for iteration `i` of a test named by `salt`; `PARAVOL_FUZZ_SEED`
/// shifts every seed, so long runs explore new inputs.
pub fn seed(salt: u64, i: usize) -> u64 {
    let base: u64 = std::env::var("PARAVOL_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    salt ^ base.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// Interesting values to splice into numeric fields.
const MAGIC: [u64; 12] = [
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    u64::MAX,
    1 << 40,
];

/// A mutation of `valid`: flipped bits, interesting integers written over
/// fields, truncation, insertion, duplication of a slice.
pub fn mutate(rng: &mut Rng, valid: &[u8]) -> Vec<u8> {
    let mut v = valid.to_vec();
    let rounds = 1 + rng.below(4);
    for _ in 0..rounds {
        let len = v.len().max(1) as u64;
        match rng.below(7) {
            0 => {
                if !v.is_empty() {
                    let i = rng.below(len) as usize;
                    v[i] ^= 1 << rng.below(8);
                }
            }
            1 => {
                if !v.is_empty() {
                    let i = rng.below(len) as usize;
                    v[i] = rng.next() as u8;
                }
            }
            2 => {
                let m = *rng.pick(&MAGIC);
                let width = *rng.pick(&[1usize, 2, 4, 8]);
                let i = rng.below(len) as usize;
                let bytes = if rng.below(2) == 0 {
                    m.to_le_bytes()
                } else {
                    m.to_be_bytes()
                };
                for (k, b) in bytes.iter().take(width).enumerate() {
                    if let Some(x) = v.get_mut(i + k) {
                        *x = *b;
                    }
                }
            }
            3 => {
                let n = rng.below(len + 1) as usize;
                v.truncate(n);
            }
            4 => {
                let i = rng.below(len + 1) as usize;
                let n = rng.below(16) as usize;
                let extra = rng.bytes(n);
                let i = i.min(v.len());
                v.splice(i..i, extra);
            }
            5 => {
                if !v.is_empty() {
                    let a = rng.below(len) as usize;
                    let b = (a + rng.below(64) as usize).min(v.len());
                    let chunk = v[a..b].to_vec();
                    let at = rng.below(v.len() as u64 + 1) as usize;
                    v.splice(at..at, chunk);
                }
            }
            _ => {
                if !v.is_empty() {
                    let i = rng.below(len) as usize;
                    v[i] = match v[i] {
                        b'0'..=b'9' => *rng.pick(b"0123456789-.e"),
                        _ => v[i].wrapping_add(1),
                    };
                }
            }
        }
    }
    v
}

/// Address-space limit (KiB) of the child that runs the inner fuzz tests:
/// an allocation larger than the readers' bounds fails there, and the child
/// aborts, naming the size.
pub const MEMORY_LIMIT_KIB: u64 = 3 << 20;

/// Runs the `#[ignore]`d test `inner` of this test binary in a child whose
/// address space is capped at [`MEMORY_LIMIT_KIB`] (`ulimit -v`), on one
/// thread, and fails if the child does. The iteration count and seed pass
/// through the environment.
pub fn run_capped(inner: &str) {
    let (ok, text) = run_capped_status(inner);
    assert!(
        ok,
        "{inner} failed under a {MEMORY_LIMIT_KIB} KiB cap:\n{text}"
    );
    assert!(text.contains("1 passed"), "{inner} did not run:\n{text}");
}

/// [`run_capped`]'s child: whether it passed, and its output.
pub fn run_capped_status(inner: &str) -> (bool, String) {
    let exe = std::env::current_exe().expect("the test binary has a path");
    let script = format!(
        "ulimit -v {MEMORY_LIMIT_KIB} && exec \"$0\" --exact {inner} --ignored --test-threads=1 --nocapture"
    );
    let out = std::process::Command::new("sh")
        .arg("-c")
        .arg(script)
        .arg(exe)
        .output()
        .expect("sh runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}
