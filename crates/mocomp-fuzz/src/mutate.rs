//! The mutation engine: a seeded RNG and byte- and token-level mutations.

/// splitmix64: small, fast, and the same on every platform.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in `0..n` (`n` > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
    /// True with probability 1/n.
    pub fn one_in(&mut self, n: usize) -> bool {
        self.below(n) == 0
    }
    pub fn pick<'a, T>(&mut self, xs: &'a [T]) -> &'a T {
        &xs[self.below(xs.len())]
    }
    /// A length biased to small values (1..=max).
    pub fn len(&mut self, max: usize) -> usize {
        let max = max.max(1);
        match self.below(4) {
            0 => 1,
            1 => 1 + self.below(max.min(8)),
            2 => 1 + self.below(max.min(64)),
            _ => 1 + self.below(max),
        }
    }
    /// FNV-1a, for per-target seeds.
    pub fn hash(b: &[u8]) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for &x in b {
            h ^= x as u64;
            h = h.wrapping_mul(0x100_0000_01b3);
        }
        h
    }
}

/// Bytes worth trying anywhere.
const INTERESTING_U8: [u8; 8] = [0, 0xff, 0x7f, 0x80, 1, 0x20, b'<', b'='];

/// 32-bit values worth trying in a length field (the input-relative ones are
/// added by [`Mutator`]).
const INTERESTING_U32: [u32; 12] = [
    0,
    1,
    2,
    0x7f,
    0xff,
    0xffff,
    1 << 20,
    (1 << 24) + 1,
    (64 << 20) + 1,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
];

/// Doubles worth trying in an 8-byte field.
const INTERESTING_F64: [f64; 8] = [
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    f64::MAX,
    f64::MIN_POSITIVE,
    -0.0,
    1e300,
    -1e300,
];

/// Numbers worth trying in text.
const HUGE_NUMBERS: [&str; 12] = [
    "99999999999999999999999999999",
    "-9223372036854775809",
    "9223372036854775807",
    "4294967296",
    "-1",
    "1e400",
    "-1e400",
    "nan",
    "inf",
    "-inf",
    "0x7fffffff",
    "1.7976931348623157e308",
];

/// Generic tokens for text targets (targets add their own).
const TEXT_TOKENS: [&str; 10] = [
    "\0", "\r\n", "\n", "&amp;", "&#x0;", "\u{fffd}", "\"", "'", "\\", "é",
];

/// Makes new inputs from a corpus.
#[derive(Debug, Clone)]
pub struct Mutator {
    /// Apply token-level (text) mutations as well.
    pub text: bool,
    /// Target-specific tokens (tags, keys, punctuation).
    pub dictionary: &'static [&'static str],
    /// Longest input produced.
    pub max_len: usize,
}

impl Mutator {
    /// A new input: a random corpus entry with 1 to 6 stacked mutations.
    pub fn mutate(&self, rng: &mut Rng, corpus: &[Vec<u8>]) -> Vec<u8> {
        let mut b = rng.pick(corpus).clone();
        let most = if rng.one_in(3) { 6 } else { 2 };
        let n = 1 + rng.below(most);
        for _ in 0..n {
            self.once(rng, &mut b, corpus);
        }
        b.truncate(self.max_len);
        b
    }

    fn once(&self, rng: &mut Rng, b: &mut Vec<u8>, corpus: &[Vec<u8>]) {
        let kinds = if self.text { 17 } else { 11 };
        match rng.below(kinds) {
            0 => bit_flip(rng, b),
            1 => {
                if !b.is_empty() {
                    let i = rng.below(b.len());
                    b[i] = *rng.pick(&INTERESTING_U8);
                }
            }
            2 => {
                if !b.is_empty() {
                    let i = rng.below(b.len());
                    let v = rng.next_u64() as u8;
                    b[i] = v;
                }
            }
            3 => insert_run(rng, b, self.max_len),
            4 => delete_run(rng, b),
            5 => duplicate_run(rng, b, self.max_len),
            6 => {
                if !b.is_empty() {
                    let n = rng.below(b.len());
                    b.truncate(n);
                }
            }
            7 => {
                let other = rng.pick(corpus).clone();
                splice(rng, b, other)
            }
            8 | 9 => length_field(rng, b),
            10 => f64_field(rng, b),
            11 => repeat_tag(rng, b, self.max_len),
            12 => delete_tag(rng, b),
            13 => nest(rng, b, self.dictionary, self.max_len),
            14 => huge_number(rng, b),
            15 => insert_token(rng, b, self.dictionary),
            _ => {
                let other = rng.pick(corpus);
                splice_lines(rng, b, other)
            }
        }
    }
}

fn bit_flip(rng: &mut Rng, b: &mut [u8]) {
    if !b.is_empty() {
        let i = rng.below(b.len());
        b[i] ^= 1 << rng.below(8);
    }
}

fn insert_run(rng: &mut Rng, b: &mut Vec<u8>, max: usize) {
    let at = rng.below(b.len() + 1);
    let n = rng.len(256).min(max.saturating_sub(b.len()));
    let run: Vec<u8> = if rng.one_in(2) {
        vec![*rng.pick(&INTERESTING_U8); n]
    } else {
        (0..n).map(|_| rng.next_u64() as u8).collect()
    };
    b.splice(at..at, run);
}

fn delete_run(rng: &mut Rng, b: &mut Vec<u8>) {
    if b.is_empty() {
        return;
    }
    let at = rng.below(b.len());
    let n = rng.len(b.len() - at);
    b.drain(at..at + n.min(b.len() - at));
}

fn duplicate_run(rng: &mut Rng, b: &mut Vec<u8>, max: usize) {
    if b.is_empty() {
        return;
    }
    let from = rng.below(b.len());
    let n = rng.len(b.len() - from).min(b.len() - from);
    let run = b[from..from + n].to_vec();
    let times = if rng.one_in(4) { 1 + rng.below(32) } else { 1 };
    let at = rng.below(b.len() + 1);
    let mut add = Vec::new();
    for _ in 0..times {
        if b.len() + add.len() + run.len() > max {
            break;
        }
        add.extend_from_slice(&run);
    }
    b.splice(at..at, add);
}

/// Prefix of `b` + suffix of `other`.
fn splice(rng: &mut Rng, b: &mut Vec<u8>, other: Vec<u8>) {
    let cut = rng.below(b.len() + 1);
    let from = rng.below(other.len() + 1);
    b.truncate(cut);
    b.extend_from_slice(&other[from..]);
}

/// Overwrites a 4-byte little-endian field: preferably one that already
/// looks like a length (a value no larger than what follows it), with a
/// large, small or off-by-one value.
fn length_field(rng: &mut Rng, b: &mut [u8]) {
    if b.len() < 4 {
        return;
    }
    let read = |b: &[u8], i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    let mut at = rng.below(b.len() - 3);
    if !rng.one_in(4) {
        // Up to 16 probes for a plausible length field.
        for _ in 0..16 {
            let i = rng.below(b.len() - 3);
            let v = read(b, i) as usize;
            if v > 0 && v <= b.len() - i - 4 {
                at = i;
                break;
            }
        }
    }
    let cur = read(b, at);
    let rest = (b.len() - at - 4) as u32;
    let v = match rng.below(6) {
        0 => *rng.pick(&INTERESTING_U32),
        1 => cur.wrapping_add(1),
        2 => cur.wrapping_sub(1),
        3 => rest.wrapping_add(rng.below(3) as u32).wrapping_sub(1),
        4 => cur.wrapping_mul(2 + rng.below(1000) as u32),
        _ => rng.next_u64() as u32,
    };
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn f64_field(rng: &mut Rng, b: &mut [u8]) {
    if b.len() < 8 {
        return;
    }
    let at = rng.below(b.len() - 7);
    let v = *rng.pick(&INTERESTING_F64);
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}

/// Byte ranges of `<...>` tags (or, without tags, of lines).
fn tags(b: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut open = None;
    for (i, &c) in b.iter().enumerate() {
        match c {
            b'<' => open = Some(i),
            b'>' => {
                if let Some(s) = open.take() {
                    out.push((s, i + 1));
                }
            }
            _ => {}
        }
    }
    if out.is_empty() {
        let mut s = 0;
        for (i, &c) in b.iter().enumerate() {
            if c == b'\n' {
                out.push((s, i + 1));
                s = i + 1;
            }
        }
        if s < b.len() {
            out.push((s, b.len()));
        }
    }
    out
}

/// Repeats a tag (or line), possibly many times.
fn repeat_tag(rng: &mut Rng, b: &mut Vec<u8>, max: usize) {
    let t = tags(b);
    if t.is_empty() {
        return;
    }
    let (s, e) = *rng.pick(&t);
    let run = b[s..e].to_vec();
    let times = match rng.below(3) {
        0 => 1,
        1 => 1 + rng.below(16),
        _ => 1 + rng.below(2000),
    };
    let mut add = Vec::new();
    for _ in 0..times {
        if b.len() + add.len() + run.len() > max {
            break;
        }
        add.extend_from_slice(&run);
    }
    b.splice(s..s, add);
}

fn delete_tag(rng: &mut Rng, b: &mut Vec<u8>) {
    let t = tags(b);
    if t.is_empty() {
        return;
    }
    let (s, e) = *rng.pick(&t);
    b.drain(s..e);
}

/// Deep nesting: for XML, `<value><array><data>` repeated (closed or not);
/// otherwise brackets / a dictionary token repeated.
fn nest(rng: &mut Rng, b: &mut Vec<u8>, dict: &[&str], max: usize) {
    let depth = match rng.below(3) {
        0 => 1 + rng.below(40),
        1 => 1 + rng.below(200),
        _ => 1 + rng.below(20_000),
    };
    let xml = b.contains(&b'<');
    let (open, close): (&[u8], &[u8]) = if xml {
        match rng.below(3) {
            0 => (b"<value><array><data>", b"</data></array></value>"),
            1 => (
                b"<value><struct><member><name>k</name>",
                b"</member></struct></value>",
            ),
            _ => (b"<value>", b"</value>"),
        }
    } else {
        match rng.below(3) {
            0 => (b"[", b"]"),
            1 => (b"{a=", b"}"),
            _ => {
                let t = rng.pick(dict).as_bytes();
                (t, b"")
            }
        }
    };
    let t = tags(b);
    let at = if t.is_empty() {
        rng.below(b.len() + 1)
    } else {
        rng.pick(&t).1
    };
    let closed = rng.one_in(2);
    let mut add = Vec::new();
    for _ in 0..depth {
        if b.len() + 2 * add.len() > max {
            break;
        }
        add.extend_from_slice(open);
    }
    if closed {
        let n = add.len() / open.len().max(1);
        for _ in 0..n {
            add.extend_from_slice(close);
        }
    }
    b.splice(at..at, add);
}

/// Replaces a run of digits (or inserts) with a huge / special number.
fn huge_number(rng: &mut Rng, b: &mut Vec<u8>) {
    let num = rng.pick(&HUGE_NUMBERS).as_bytes();
    let digits: Vec<usize> = b
        .iter()
        .enumerate()
        .filter(|(_, c)| c.is_ascii_digit())
        .map(|(i, _)| i)
        .collect();
    if digits.is_empty() {
        let at = rng.below(b.len() + 1);
        b.splice(at..at, num.iter().copied());
        return;
    }
    let s = *rng.pick(&digits);
    let mut e = s;
    while e < b.len() && (b[e].is_ascii_digit() || b[e] == b'.') {
        e += 1;
    }
    let mut s = s;
    while s > 0 && (b[s - 1].is_ascii_digit() || b[s - 1] == b'-') {
        s -= 1;
    }
    b.splice(s..e, num.iter().copied());
}

fn insert_token(rng: &mut Rng, b: &mut Vec<u8>, dict: &[&str]) {
    let tok = if dict.is_empty() || rng.one_in(3) {
        *rng.pick(&TEXT_TOKENS)
    } else {
        *rng.pick(dict)
    };
    let t = tags(b);
    let at = if !t.is_empty() && rng.one_in(2) {
        let (s, e) = *rng.pick(&t);
        if rng.one_in(2) {
            s
        } else {
            e
        }
    } else {
        rng.below(b.len() + 1)
    };
    if rng.one_in(4) {
        // Replace the tag / line there instead of inserting.
        if let Some(&(s, e)) = t.iter().find(|(s, _)| *s == at) {
            b.splice(s..e, tok.bytes());
            return;
        }
    }
    b.splice(at..at, tok.bytes());
}

/// Replaces a line (or tag) of `b` with one from `other`.
fn splice_lines(rng: &mut Rng, b: &mut Vec<u8>, other: &[u8]) {
    let (tb, to) = (tags(b), tags(other));
    if tb.is_empty() || to.is_empty() {
        return;
    }
    let (s, e) = *rng.pick(&tb);
    let (os, oe) = *rng.pick(&to);
    b.splice(s..e, other[os..oe].iter().copied());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_is_deterministic_and_mutations_stay_bounded() {
        let corpus = vec![
            b"<value><i4>1</i4></value>".to_vec(),
            vec![4, 0, 0, 0, 1, 2, 3, 4],
            Vec::new(),
        ];
        let m = Mutator {
            text: true,
            dictionary: &["<array>", "x = 1"],
            max_len: 4096,
        };
        let run = |seed| {
            let mut r = Rng::new(seed);
            (0..2000)
                .map(|_| m.mutate(&mut r, &corpus))
                .collect::<Vec<_>>()
        };
        let a = run(7);
        assert_eq!(a, run(7));
        assert_ne!(a, run(8));
        assert!(a.iter().all(|x| x.len() <= 4096));
        assert!(a.iter().any(|x| x.len() > 100));
    }
}
