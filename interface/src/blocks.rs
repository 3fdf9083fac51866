//! Blocks of alike fields: how prompts describe a long observation vector in a few lines.

use serde::Serialize;

use crate::descriptor::{describe, Field};

/// Fields that read alike, described once: a run of a long observation vector such as Ant's
/// 78 contact-wrench values or SpaceMining's asteroid slots. A field unlike any other is a
/// block of one. Built by [`blocks`] from the descriptor alone, so prompts stay short without
/// env-specific text in the host.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Block {
    /// The members' names, compactly: a single name, `hip{1..4}_angle`, or
    /// `{torso, leg1_root}_contact_{tx, fz}`.
    pub names: String,
    /// Every member's name, in index order.
    pub members: Vec<String>,
    /// Indices of the members within the field list.
    pub indices: Vec<usize>,
    /// The shared meaning; where the members differ by a number, it reads `#`.
    pub meaning: String,
    /// The shared unit.
    pub unit: String,
    /// The shared range, if every member has the same one.
    pub range: Option<(f64, f64)>,
}

impl Block {
    /// The names with `suffix` (e.g. `()`) after each: `a(), b()`, or after the pattern.
    pub fn names_with(&self, suffix: &str) -> String {
        if self.members.len() > 1 && self.names == self.members.join(", ") {
            self.members.iter().map(|m| format!("{m}{suffix}")).collect::<Vec<_>>().join(", ")
        } else {
            format!("{}{suffix}", self.names)
        }
    }

    /// The shared meaning with unit and range, as prompts show it.
    pub fn doc(&self) -> String {
        describe(&self.meaning, &self.unit, self.range)
    }

    /// The indices as text: `[5]`, `[27..=104]`, `[0, 3, .., 42]` for a uniform stride, else
    /// each index.
    pub fn index_text(&self) -> String {
        let ix = &self.indices;
        let (first, last) = (ix[0], ix[ix.len() - 1]);
        let uniform = ix.windows(2).all(|w| w[1] - w[0] == ix[1.min(ix.len() - 1)] - first);
        match ix.len() {
            1 => format!("[{first}]"),
            n if last - first + 1 == n => format!("[{first}..={last}]"),
            n if uniform && n > 3 => format!("[{first}, {}, .., {last}]", ix[1]),
            _ => format!("[{}]", ix.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(", ")),
        }
    }
}

/// Smallest group of alike fields described as one block.
const MIN_BLOCK: usize = 3;

/// Groups `fields` into blocks: fields whose meanings are equal once numbers are masked, with
/// the same unit, form one block (in order of their first member) when there are at least
/// three of them; every other field is a block of its own.
pub fn blocks(fields: &[Field]) -> Vec<Block> {
    fn key(f: &Field) -> (String, &str) {
        (mask_digits(&f.meaning), f.unit.as_str())
    }
    let mut out: Vec<Block> = Vec::new();
    let mut placed = vec![false; fields.len()];
    for i in 0..fields.len() {
        if placed[i] {
            continue;
        }
        let k = key(&fields[i]);
        let same: Vec<usize> = (i..fields.len()).filter(|&j| !placed[j] && key(&fields[j]) == k).collect();
        let group = if same.len() >= MIN_BLOCK && lossless(fields, &same) { same } else { vec![i] };
        for &j in &group {
            placed[j] = true;
        }
        let members: Vec<&str> = group.iter().map(|&j| fields[j].name.as_str()).collect();
        let range = fields[group[0]].range.filter(|r| group.iter().all(|&j| fields[j].range == Some(*r)));
        let meanings: Vec<&str> = group.iter().map(|&j| fields[j].meaning.as_str()).collect();
        let meaning = shared_meaning(&meanings);
        let names = compact_names(&members);
        let members = members.into_iter().map(str::to_string).collect();
        out.push(Block { names, members, indices: group, meaning, unit: fields[i].unit.clone(), range });
    }
    out
}

/// Splits `s` into alternating runs of digits and of other characters.
fn runs(s: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut start = 0;
    let b = s.as_bytes();
    for i in 1..=b.len() {
        if i == b.len() || b[i].is_ascii_digit() != b[i - 1].is_ascii_digit() {
            out.push(&s[start..i]);
            start = i;
        }
    }
    out
}

/// Whether the block's `#` loses nothing: every number that differs between the members'
/// meanings is a number in that member's name (`hip3_angle`: "leg 3"), so the name says it.
fn lossless(fields: &[Field], group: &[usize]) -> bool {
    let split: Vec<Vec<&str>> = group.iter().map(|&j| runs(&fields[j].meaning)).collect();
    group.iter().zip(&split).all(|(&j, mine)| {
        let in_name: Vec<&str> =
            runs(&fields[j].name).into_iter().filter(|r| r.starts_with(|c: char| c.is_ascii_digit())).collect();
        mine.iter().enumerate().all(|(i, r)| {
            let differs = split.iter().any(|o| o.get(i) != Some(r));
            !differs || !r.starts_with(|c: char| c.is_ascii_digit()) || in_name.contains(r)
        })
    })
}

/// Meanings equal up to numbers, with `#` for each number that differs between them (a
/// number they share, like "0 when empty", stays).
fn shared_meaning(meanings: &[&str]) -> String {
    let split: Vec<Vec<&str>> = meanings.iter().map(|m| runs(m)).collect();
    split[0]
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let differs = split.iter().any(|o| o.get(i) != Some(r));
            if differs && r.starts_with(|c: char| c.is_ascii_digit()) {
                "#"
            } else {
                r
            }
        })
        .collect()
}

fn mask_digits(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        if c.is_ascii_digit() {
            if !out.ends_with('#') {
                out.push('#');
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// `hip{1..4}_angle` when the names differ by one consecutive number, `{a, b}_{x, y}` when they
/// are every pairing of heads and last segments, else the names joined by commas.
fn compact_names(names: &[&str]) -> String {
    if names.len() == 1 {
        return names[0].to_string();
    }
    if let Some(s) = numbered(names) {
        return s;
    }
    let split: Vec<(&str, &str)> = names.iter().map(|n| n.rsplit_once('_').unwrap_or((n, ""))).collect();
    let mut heads: Vec<&str> = Vec::new();
    let mut tails: Vec<&str> = Vec::new();
    for (h, t) in &split {
        if !heads.contains(h) {
            heads.push(h);
        }
        if !tails.contains(t) {
            tails.push(t);
        }
    }
    let product = heads.len() * tails.len() == names.len()
        && !tails.contains(&"")
        && heads.iter().all(|h| tails.iter().all(|t| split.contains(&(*h, *t))));
    if product && heads.len() > 1 && tails.len() > 1 {
        return format!("{{{}}}_{{{}}}", heads.join(", "), tails.join(", "));
    }
    names.join(", ")
}

/// `prefix{a..b}suffix` when every name is the same text around one number and the numbers run
/// consecutively.
fn numbered(names: &[&str]) -> Option<String> {
    let parts: Vec<(&str, u64, &str)> = names
        .iter()
        .map(|n| {
            let start = n.find(|c: char| c.is_ascii_digit())?;
            let len = n[start..].find(|c: char| !c.is_ascii_digit()).unwrap_or(n.len() - start);
            Some((&n[..start], n[start..start + len].parse().ok()?, &n[start + len..]))
        })
        .collect::<Option<_>>()?;
    let (p, _, s) = parts[0];
    let mut numbers: Vec<u64> = parts.iter().map(|(_, v, _)| *v).collect();
    numbers.sort_unstable();
    let first = numbers[0];
    let consecutive = parts.iter().all(|(pi, _, si)| *pi == p && *si == s)
        && numbers.iter().enumerate().all(|(i, v)| *v == first + i as u64);
    consecutive.then(|| format!("{p}{{{first}..{}}}{s}", first + parts.len() as u64 - 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alike_fields_form_blocks_with_compact_names() {
        let f = |name: &'static str, meaning: &'static str| Field::unbounded(name, meaning, "m");
        let fields = [
            f("x", "position"),
            f("hip1_angle", "hip angle of leg 1"),
            f("ankle1_angle", "ankle of leg 1"),
            f("hip2_angle", "hip angle of leg 2"),
            f("hip3_angle", "hip angle of leg 3"),
            f("a_fx", "wrench"),
            f("a_fy", "wrench"),
            f("b_fx", "wrench"),
            f("b_fy", "wrench"),
            f("ankle2_angle", "ankle of leg 2"),
        ];
        let b = blocks(&fields);
        let names: Vec<&str> = b.iter().map(|b| b.names.as_str()).collect();
        assert_eq!(names, ["x", "hip{1..3}_angle", "ankle1_angle", "{a, b}_{fx, fy}", "ankle2_angle"]);
        assert_eq!(b[1].meaning, "hip angle of leg #");
        assert_eq!(b[1].index_text(), "[1, 3, 4]");
        assert_eq!(b[3].index_text(), "[5..=8]");
        assert_eq!(b.iter().map(|b| b.members.len()).sum::<usize>(), fields.len(), "every field in exactly one block");
        assert_eq!(b[3].meaning, "wrench", "equal meanings are kept as written");
        assert_eq!(shared_meaning(&["slot 1 (0 when empty)", "slot 12 (0 when empty)"]), "slot # (0 when empty)");
        let listed = blocks(&[f("x1", "same 1"), f("y2", "same 2"), f("z3", "same 3")]);
        assert_eq!(listed[0].names_with("()"), "x1(), y2(), z3()");
        assert_eq!(b[1].names_with("()"), "hip{1..3}_angle()");
        let unordered = blocks(&[f("k3", "k #3"), f("k1", "k #1"), f("k2", "k #2")]);
        assert_eq!(unordered[0].names, "k{1..3}");
        // A number the names do not carry would be lost: no block.
        let rays =
            blocks(&[f("ray1", "ray 1 at 0.15 rad"), f("ray2", "ray 2 at 0.30 rad"), f("ray3", "ray 3 at 0.45 rad")]);
        assert_eq!(rays.len(), 3);
    }
}
