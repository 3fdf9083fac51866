//! One component's expression: tokens, a small grammar (numbers, the env's accessors, + - * /,
//! unary minus, a few methods, parentheses, bounded depth and length) and its rendering as
//! checked Rust or AssemblyScript.

use super::*;

#[derive(Debug, Clone, PartialEq)]
pub(super) enum Tok {
    Num(String),
    Ident(String),
    Sym(char),
}

pub(super) fn tokenize(s: &str) -> Result<Vec<Tok>, ExprError> {
    let cs: Vec<char> = s.chars().collect();
    let mut i = 0;
    let mut out = Vec::new();
    while i < cs.len() {
        let c = cs[i];
        if c.is_whitespace() {
            i += 1;
        } else if c.is_ascii_digit() {
            let st = i;
            while i < cs.len() && cs[i].is_ascii_digit() {
                i += 1;
            }
            if i + 1 < cs.len() && cs[i] == '.' && cs[i + 1].is_ascii_digit() {
                i += 1;
                while i < cs.len() && cs[i].is_ascii_digit() {
                    i += 1;
                }
            }
            out.push(Tok::Num(cs[st..i].iter().collect()));
        } else if c.is_ascii_alphabetic() || c == '_' {
            let st = i;
            while i < cs.len() && (cs[i].is_ascii_alphanumeric() || cs[i] == '_') {
                i += 1;
            }
            out.push(Tok::Ident(cs[st..i].iter().collect()));
        } else if "+-*/().,".contains(c) {
            out.push(Tok::Sym(c));
            i += 1;
        } else {
            return Err(ExprError(format!("unexpected character `{c}`")));
        }
    }
    Ok(out)
}

/// A checked expression: the same tree renders as Rust or AssemblyScript.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Ast {
    /// A decimal literal with a fractional part (`2` is read as `2.0`).
    Num(String),
    /// Index into the env's [`Term`]s.
    Term(usize),
    Neg(Box<Ast>),
    Bin(Box<Ast>, char, Box<Ast>),
    Paren(Box<Ast>),
    Call(Box<Ast>, Method),
}

#[derive(Debug, Clone, PartialEq)]
pub(super) enum Method {
    Unary(&'static str),
    Powi(u8),
    Min(Box<Ast>),
    Max(Box<Ast>),
    Clamp(Box<Ast>, Box<Ast>),
}

impl Ast {
    fn render(&self, terms: &[Term], lang: Lang) -> String {
        let r = |a: &Ast| a.render(terms, lang);
        match (self, lang) {
            (Ast::Num(n), Lang::Rust) => format!("{n}_f32"),
            (Ast::Num(n), Lang::AssemblyScript) => format!("<f32>{n}"),
            (Ast::Term(i), Lang::Rust) => terms[*i].code.clone(),
            (Ast::Term(i), Lang::AssemblyScript) => terms[*i].code_as.clone(),
            (Ast::Neg(a), _) => format!("-{}", r(a)),
            (Ast::Bin(a, op, b), _) => format!("{} {op} {}", r(a), r(b)),
            (Ast::Paren(a), _) => format!("({})", r(a)),
            (Ast::Call(base, m), Lang::Rust) => {
                let b = r(base);
                match m {
                    Method::Unary(name) => format!("{b}.{name}()"),
                    Method::Powi(k) => format!("{b}.powi({k})"),
                    Method::Min(a) => format!("{b}.min({})", r(a)),
                    Method::Max(a) => format!("{b}.max({})", r(a)),
                    // f32::clamp panics when lo > hi (or either is NaN); guard it.
                    Method::Clamp(lo, hi) => {
                        let (lo, hi) = (r(lo), r(hi));
                        format!("{b}.max(({lo}).min({hi})).min(({lo}).max({hi}))")
                    }
                }
            }
            (Ast::Call(base, m), Lang::AssemblyScript) => {
                let b = r(base);
                match m {
                    Method::Unary(name) => format!("Mathf.{name}({b})"),
                    Method::Powi(k) => format!("Mathf.pow({b}, <f32>{k})"),
                    Method::Min(a) => format!("Mathf.min({b}, {})", r(a)),
                    Method::Max(a) => format!("Mathf.max({b}, {})", r(a)),
                    Method::Clamp(lo, hi) => {
                        let (lo, hi) = (r(lo), r(hi));
                        format!("Mathf.min(Mathf.max({b}, Mathf.min({lo}, {hi})), Mathf.max({lo}, {hi}))")
                    }
                }
            }
        }
    }
}

pub(super) struct Parser<'a> {
    toks: Vec<Tok>,
    pos: usize,
    terms: &'a [Term],
    depth: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<&Tok> {
        self.toks.get(self.pos)
    }

    fn eat_sym(&mut self, c: char) -> bool {
        if self.peek() == Some(&Tok::Sym(c)) {
            self.pos += 1;
            true
        } else {
            false
        }
    }

    fn expect_sym(&mut self, c: char) -> Result<(), ExprError> {
        if self.eat_sym(c) {
            Ok(())
        } else {
            Err(ExprError(format!("expected `{c}`")))
        }
    }

    fn ident(&mut self) -> Result<String, ExprError> {
        match self.toks.get(self.pos).cloned() {
            Some(Tok::Ident(s)) => {
                self.pos += 1;
                Ok(s)
            }
            _ => Err(ExprError("expected a name".into())),
        }
    }

    fn deeper(&mut self) -> Result<(), ExprError> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(ExprError("nested too deeply".into()));
        }
        Ok(())
    }

    fn expr(&mut self) -> Result<Ast, ExprError> {
        self.deeper()?;
        let mut e = self.term()?;
        while let Some(Tok::Sym(c @ ('+' | '-'))) = self.peek().cloned() {
            self.pos += 1;
            e = Ast::Bin(Box::new(e), c, Box::new(self.term()?));
        }
        self.depth -= 1;
        Ok(e)
    }

    fn term(&mut self) -> Result<Ast, ExprError> {
        let mut e = self.factor()?;
        while let Some(Tok::Sym(c @ ('*' | '/'))) = self.peek().cloned() {
            self.pos += 1;
            e = Ast::Bin(Box::new(e), c, Box::new(self.factor()?));
        }
        Ok(e)
    }

    fn factor(&mut self) -> Result<Ast, ExprError> {
        if self.eat_sym('-') {
            self.deeper()?;
            let f = self.factor()?;
            self.depth -= 1;
            return Ok(Ast::Neg(Box::new(f)));
        }
        self.primary()
    }

    fn number(&mut self) -> Option<Ast> {
        if let Some(Tok::Num(n)) = self.peek().cloned() {
            self.pos += 1;
            return Some(Ast::Num(if n.contains('.') { n } else { format!("{n}.0") }));
        }
        None
    }

    fn primary(&mut self) -> Result<Ast, ExprError> {
        if let Some(n) = self.number() {
            return Ok(n);
        }
        let base = if self.eat_sym('(') {
            let e = self.expr()?;
            self.expect_sym(')')?;
            Ast::Paren(Box::new(e))
        } else {
            self.value()?
        };
        self.methods(base)
    }

    /// `t.NAME()`, `t.obs.NAME()`, `t.next.NAME()` or `t.action.NAME()`, checked against the terms.
    fn value(&mut self) -> Result<Ast, ExprError> {
        let t = self.ident()?;
        if t != "t" {
            return Err(ExprError(format!("unknown name `{t}` (values are read as t.NAME())")));
        }
        let mut path = vec![t];
        loop {
            self.expect_sym('.')?;
            let id = self.ident()?;
            if self.eat_sym('(') {
                self.expect_sym(')')?;
                let mut written = format!("{}.{id}()", path.join("."));
                if path.len() == 2 && path[1] == "next" {
                    written = format!("t.{id}()");
                }
                return self
                    .terms
                    .iter()
                    .position(|term| term.name == written)
                    .map(Ast::Term)
                    .ok_or_else(|| ExprError(format!("`{written}` is not one of the env's values")));
            }
            path.push(id);
            if path.len() > 2 {
                return Err(ExprError("unknown accessor path".into()));
            }
        }
    }

    fn methods(&mut self, mut base: Ast) -> Result<Ast, ExprError> {
        let mut n = 0;
        while self.peek() == Some(&Tok::Sym('.')) {
            n += 1;
            if n > 4 {
                return Err(ExprError("too many chained methods".into()));
            }
            self.pos += 1;
            let m = self.ident()?;
            self.expect_sym('(')?;
            let method = match m.as_str() {
                _ if UNARY_METHODS.contains(&m.as_str()) => {
                    Method::Unary(UNARY_METHODS.iter().find(|u| **u == m).expect("contained"))
                }
                "powi" => match self.peek().cloned() {
                    Some(Tok::Num(k)) if !k.contains('.') && k.len() == 1 && ("1".."5").contains(&k.as_str()) => {
                        self.pos += 1;
                        Method::Powi(k.parse().expect("one digit"))
                    }
                    _ => return Err(ExprError("powi takes an integer 1 to 4".into())),
                },
                "min" => Method::Min(Box::new(self.expr()?)),
                "max" => Method::Max(Box::new(self.expr()?)),
                "clamp" => {
                    let lo = self.expr()?;
                    self.expect_sym(',')?;
                    Method::Clamp(Box::new(lo), Box::new(self.expr()?))
                }
                other => {
                    return Err(ExprError(format!(
                        "method `{other}` is not allowed (abs, exp, tanh, sqrt, powi, min, max, clamp)"
                    )))
                }
            };
            self.expect_sym(')')?;
            base = Ast::Call(Box::new(base), method);
        }
        Ok(base)
    }
}

/// Why a formula was refused: what the grammar expected or what is unknown, for Repair.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ExprError(pub String);

/// Parses one expression against env `d`'s terms, returning the code it stands for in `lang`.
pub fn parse_expr_in(expr: &str, d: &EnvDescriptor, lang: Lang) -> Result<String, ExprError> {
    if expr.len() > MAX_EXPR_CHARS {
        return Err(ExprError(format!("longer than {MAX_EXPR_CHARS} characters")));
    }
    let terms = terms(d);
    let mut p = Parser { toks: tokenize(expr)?, pos: 0, terms: &terms, depth: 0 };
    if p.toks.is_empty() {
        return Err(ExprError("empty expression".into()));
    }
    let out = p.expr()?;
    if p.pos != p.toks.len() {
        return Err(ExprError(format!(
            "unexpected `{}` after the expression",
            match &p.toks[p.pos] {
                Tok::Num(n) | Tok::Ident(n) => n.clone(),
                Tok::Sym(c) => c.to_string(),
            }
        )));
    }
    Ok(out.render(&terms, lang))
}

/// Parses one expression against env `d`'s terms, returning the Rust it stands for.
pub fn parse_expr(expr: &str, d: &EnvDescriptor) -> Result<String, ExprError> {
    parse_expr_in(expr, d, Lang::Rust)
}
