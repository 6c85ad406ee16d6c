//! The grammar of one expression, parsed into a small tree with the position of every
//! name, so that name resolution can point at it.
//!
//! ```text
//! sum     := product (("+" | "-") product)*
//! product := unary (("*" | "/") unary)*
//! unary   := ("-" | "+") unary | power
//! power   := atom (("^" | "**") unary)?          right-associative: 2^3^2 = 2^9
//! atom    := number | name | name "(" sum ("," sum)* ")" | "(" sum ")"
//! number  := digits ["." digits] [("e" | "E") ["+" | "-"] digits]  (or "." digits …)
//! ```
//!
//! A power binds tighter than a unary minus on its left, as in mathematics and Python:
//! `-x^2` is −(x²). Its exponent may carry a sign (`x^-2`). Positions are 1-based
//! columns, counted in characters.
//!
//! The parser is recursive descent with an explicit depth bound, so that a deeply
//! nested input is refused instead of overflowing the stack, and it counts the nodes it
//! makes against a budget shared by all the model's expressions.

use crate::error::ModelError;

/// A function of the language, with its number of arguments.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum Function {
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Atan2,
    Sinh,
    Cosh,
    Tanh,
    Exp,
    Log,
    Sqrt,
    Abs,
    Min,
    Max,
}

impl Function {
    /// Every function, for look-ups by name and for refusing them as names.
    pub(crate) const ALL: [Function; 16] = [
        Function::Sin,
        Function::Cos,
        Function::Tan,
        Function::Asin,
        Function::Acos,
        Function::Atan,
        Function::Atan2,
        Function::Sinh,
        Function::Cosh,
        Function::Tanh,
        Function::Exp,
        Function::Log,
        Function::Sqrt,
        Function::Abs,
        Function::Min,
        Function::Max,
    ];

    pub(crate) fn name(self) -> &'static str {
        match self {
            Function::Sin => "sin",
            Function::Cos => "cos",
            Function::Tan => "tan",
            Function::Asin => "asin",
            Function::Acos => "acos",
            Function::Atan => "atan",
            Function::Atan2 => "atan2",
            Function::Sinh => "sinh",
            Function::Cosh => "cosh",
            Function::Tanh => "tanh",
            Function::Exp => "exp",
            Function::Log => "log",
            Function::Sqrt => "sqrt",
            Function::Abs => "abs",
            Function::Min => "min",
            Function::Max => "max",
        }
    }

    pub(crate) fn arity(self) -> usize {
        match self {
            Function::Atan2 | Function::Min | Function::Max => 2,
            _ => 1,
        }
    }

    pub(crate) fn named(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|function| function.name() == name)
    }
}

/// One node of a parsed expression; children are indices into [`Parsed::nodes`].
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Ast {
    Number(f64),
    /// A name, with its column for the error that may name it.
    Name {
        name: String,
        column: usize,
    },
    Negate(usize),
    Add(usize, usize),
    Subtract(usize, usize),
    Multiply(usize, usize),
    Divide(usize, usize),
    Power(usize, usize),
    Call {
        function: Function,
        arguments: Vec<usize>,
    },
}

/// A parsed expression: its nodes, children before parents, and the root.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Parsed {
    pub(crate) nodes: Vec<Ast>,
    pub(crate) root: usize,
}

impl Parsed {
    /// The names the expression uses, with their columns, in order of appearance.
    pub(crate) fn names(&self) -> impl Iterator<Item = (&str, usize)> {
        self.nodes.iter().filter_map(|node| match node {
            Ast::Name { name, column } => Some((name.as_str(), *column)),
            _ => None,
        })
    }
}

/// How deeply parentheses, calls, signs and powers may nest: every nested expression
/// passes through `unary`, which counts the depth.
pub(crate) const MAX_DEPTH: usize = 128;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Token<'a> {
    Number(f64),
    Name(&'a str),
    Plus,
    Minus,
    Star,
    Slash,
    Caret,
    Open,
    Close,
    Comma,
    End,
}

impl Token<'_> {
    fn describe(&self) -> String {
        match self {
            Token::Number(value) => format!("the number {value}"),
            Token::Name(name) => format!("`{name}`"),
            Token::Plus => "`+`".into(),
            Token::Minus => "`-`".into(),
            Token::Star => "`*`".into(),
            Token::Slash => "`/`".into(),
            Token::Caret => "a power".into(),
            Token::Open => "`(`".into(),
            Token::Close => "`)`".into(),
            Token::Comma => "`,`".into(),
            Token::End => "the end of the expression".into(),
        }
    }
}

/// Splits `text` into tokens with their columns.
fn tokens<'a>(field: &str, text: &'a str) -> Result<Vec<(Token<'a>, usize)>, ModelError> {
    let mut tokens = Vec::new();
    let bytes = text.as_bytes();
    let mut at = 0;
    // Columns count characters; every token is ASCII, so only the bytes skipped as
    // white space or refused need care.
    let column_of = |byte: usize| text[..byte].chars().count() + 1;
    while at < bytes.len() {
        let start = at;
        let byte = bytes[at];
        let token = match byte {
            b' ' | b'\t' | b'\n' | b'\r' => {
                at += 1;
                continue;
            }
            b'+' => Token::Plus,
            b'-' => Token::Minus,
            b'*' if bytes.get(at + 1) == Some(&b'*') => {
                at += 1;
                Token::Caret
            }
            b'*' => Token::Star,
            b'/' => Token::Slash,
            b'^' => Token::Caret,
            b'(' => Token::Open,
            b')' => Token::Close,
            b',' => Token::Comma,
            b'0'..=b'9' | b'.' => {
                let end = number_end(bytes, at);
                let lexeme = &text[at..end];
                let value: f64 = lexeme
                    .parse()
                    .map_err(|_| ModelError::parse(field, column_of(start), format!("`{lexeme}` is not a number")))?;
                if !value.is_finite() {
                    return Err(ModelError::parse(
                        field,
                        column_of(start),
                        format!("`{lexeme}` is beyond the largest number"),
                    ));
                }
                at = end;
                tokens.push((Token::Number(value), column_of(start)));
                continue;
            }
            b'a'..=b'z' | b'A'..=b'Z' | b'_' => {
                let mut end = at + 1;
                while end < bytes.len() && (bytes[end].is_ascii_alphanumeric() || bytes[end] == b'_') {
                    end += 1;
                }
                at = end;
                tokens.push((Token::Name(&text[start..end]), column_of(start)));
                continue;
            }
            _ => {
                let character = text[start..].chars().next().unwrap_or('?');
                return Err(ModelError::parse(
                    field,
                    column_of(start),
                    format!("unexpected character `{character}`"),
                ));
            }
        };
        at += 1;
        tokens.push((token, column_of(start)));
    }
    tokens.push((Token::End, column_of(bytes.len())));
    Ok(tokens)
}

/// The end of the number starting at `at`: digits, a fraction, an exponent.
fn number_end(bytes: &[u8], mut at: usize) -> usize {
    let digits = |at: &mut usize| {
        while *at < bytes.len() && bytes[*at].is_ascii_digit() {
            *at += 1;
        }
    };
    digits(&mut at);
    if at < bytes.len() && bytes[at] == b'.' {
        at += 1;
        digits(&mut at);
    }
    if at < bytes.len() && (bytes[at] == b'e' || bytes[at] == b'E') {
        let mut exponent = at + 1;
        if exponent < bytes.len() && (bytes[exponent] == b'+' || bytes[exponent] == b'-') {
            exponent += 1;
        }
        if exponent < bytes.len() && bytes[exponent].is_ascii_digit() {
            at = exponent;
            digits(&mut at);
        }
    }
    at
}

/// A parser over one expression's tokens, adding to a node budget shared by the model.
struct Parser<'a, 'b> {
    field: &'b str,
    tokens: Vec<(Token<'a>, usize)>,
    next: usize,
    nodes: Vec<Ast>,
    /// Nodes the model may still make.
    budget: &'b mut usize,
    depth: usize,
}

impl<'a> Parser<'a, '_> {
    fn peek(&self) -> Token<'a> {
        self.tokens[self.next].0
    }

    fn column(&self) -> usize {
        self.tokens[self.next].1
    }

    fn advance(&mut self) {
        if self.next + 1 < self.tokens.len() {
            self.next += 1;
        }
    }

    fn error(&self, reason: impl Into<String>) -> ModelError {
        ModelError::parse(self.field, self.column(), reason)
    }

    fn push(&mut self, node: Ast) -> Result<usize, ModelError> {
        if *self.budget == 0 {
            return Err(self.error("the model has more expression nodes than allowed"));
        }
        *self.budget -= 1;
        self.nodes.push(node);
        Ok(self.nodes.len() - 1)
    }

    fn descend(&mut self) -> Result<(), ModelError> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(self.error(format!("nested more than {MAX_DEPTH} levels deep")));
        }
        Ok(())
    }

    fn sum(&mut self) -> Result<usize, ModelError> {
        let mut left = self.product()?;
        loop {
            let combine = match self.peek() {
                Token::Plus => Ast::Add as fn(usize, usize) -> Ast,
                Token::Minus => Ast::Subtract,
                _ => return Ok(left),
            };
            self.advance();
            let right = self.product()?;
            left = self.push(combine(left, right))?;
        }
    }

    fn product(&mut self) -> Result<usize, ModelError> {
        let mut left = self.unary()?;
        loop {
            let combine = match self.peek() {
                Token::Star => Ast::Multiply as fn(usize, usize) -> Ast,
                Token::Slash => Ast::Divide,
                _ => return Ok(left),
            };
            self.advance();
            let right = self.unary()?;
            left = self.push(combine(left, right))?;
        }
    }

    fn unary(&mut self) -> Result<usize, ModelError> {
        self.descend()?;
        let node = match self.peek() {
            Token::Minus => {
                self.advance();
                let operand = self.unary()?;
                self.push(Ast::Negate(operand))
            }
            Token::Plus => {
                self.advance();
                self.unary()
            }
            _ => self.power(),
        };
        self.depth -= 1;
        node
    }

    fn power(&mut self) -> Result<usize, ModelError> {
        let base = self.atom()?;
        if self.peek() != Token::Caret {
            return Ok(base);
        }
        self.advance();
        let exponent = self.unary()?;
        self.push(Ast::Power(base, exponent))
    }

    fn atom(&mut self) -> Result<usize, ModelError> {
        let column = self.column();
        match self.peek() {
            Token::Number(value) => {
                self.advance();
                self.push(Ast::Number(value))
            }
            Token::Name(name) => {
                self.advance();
                if self.peek() != Token::Open {
                    if Function::named(name).is_some() {
                        return Err(ModelError::parse(
                            self.field,
                            column,
                            format!("`{name}` is a function: call it as {name}(…)"),
                        ));
                    }
                    return self.push(Ast::Name {
                        name: name.to_string(),
                        column,
                    });
                }
                let Some(function) = Function::named(name) else {
                    return Err(ModelError::parse(
                        self.field,
                        column,
                        format!("unknown function `{name}`"),
                    ));
                };
                self.advance();
                let mut arguments = Vec::with_capacity(function.arity());
                loop {
                    arguments.push(self.sum()?);
                    match self.peek() {
                        Token::Comma if arguments.len() < function.arity() => self.advance(),
                        Token::Close if arguments.len() == function.arity() => break,
                        _ => {
                            return Err(self.error(format!(
                                "{name} takes {} argument{}",
                                function.arity(),
                                if function.arity() == 1 { "" } else { "s" }
                            )));
                        }
                    }
                }
                self.advance();
                self.push(Ast::Call { function, arguments })
            }
            Token::Open => {
                self.advance();
                let inner = self.sum()?;
                if self.peek() != Token::Close {
                    return Err(self.error(format!("expected `)`, found {}", self.peek().describe())));
                }
                self.advance();
                Ok(inner)
            }
            other => Err(self.error(format!("expected a number, a name or `(`, found {}", other.describe()))),
        }
    }
}

/// Parses the expression `text` of `field`, taking its nodes from `budget`.
pub(crate) fn parse(field: &str, text: &str, budget: &mut usize) -> Result<Parsed, ModelError> {
    let tokens = tokens(field, text)?;
    let mut parser = Parser {
        field,
        tokens,
        next: 0,
        nodes: Vec::new(),
        budget,
        depth: 0,
    };
    let root = parser.sum()?;
    if parser.peek() != Token::End {
        return Err(parser.error(format!("unexpected {}", parser.peek().describe())));
    }
    Ok(Parsed {
        nodes: parser.nodes,
        root,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parsed(text: &str) -> Parsed {
        parse("test", text, &mut 1000).expect("parses")
    }

    fn error(text: &str) -> ModelError {
        parse("test", text, &mut 1000).expect_err("refused")
    }

    /// The tree printed with every operation parenthesised.
    fn shown(text: &str) -> String {
        fn show(parsed: &Parsed, node: usize) -> String {
            match &parsed.nodes[node] {
                Ast::Number(value) => format!("{value}"),
                Ast::Name { name, .. } => name.clone(),
                Ast::Negate(a) => format!("(-{})", show(parsed, *a)),
                Ast::Add(a, b) => format!("({} + {})", show(parsed, *a), show(parsed, *b)),
                Ast::Subtract(a, b) => format!("({} - {})", show(parsed, *a), show(parsed, *b)),
                Ast::Multiply(a, b) => format!("({} * {})", show(parsed, *a), show(parsed, *b)),
                Ast::Divide(a, b) => format!("({} / {})", show(parsed, *a), show(parsed, *b)),
                Ast::Power(a, b) => format!("({} ^ {})", show(parsed, *a), show(parsed, *b)),
                Ast::Call { function, arguments } => format!(
                    "{}({})",
                    function.name(),
                    arguments
                        .iter()
                        .map(|a| show(parsed, *a))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            }
        }
        let parsed = parsed(text);
        show(&parsed, parsed.root)
    }

    #[test]
    fn precedence_and_associativity_are_those_of_mathematics() {
        assert_eq!(shown("-x^2"), "(-(x ^ 2))");
        assert_eq!(shown("2^3^2"), "(2 ^ (3 ^ 2))");
        assert_eq!(shown("2**3**2"), "(2 ^ (3 ^ 2))");
        assert_eq!(shown("x^-2"), "(x ^ (-2))");
        assert_eq!(shown("a - b - c"), "((a - b) - c)");
        assert_eq!(shown("a / b / c"), "((a / b) / c)");
        assert_eq!(shown("a + b * c"), "(a + (b * c))");
        assert_eq!(shown("-a * b"), "((-a) * b)");
        assert_eq!(shown("(a + b) * c"), "((a + b) * c)");
        assert_eq!(
            shown("atan2(y, x) + min(a, max(b, c))"),
            "(atan2(y, x) + min(a, max(b, c)))"
        );
        assert_eq!(shown("+x"), "x");
    }

    #[test]
    fn numbers_take_every_usual_form() {
        for (text, value) in [
            ("1.287e12", 1.287e12),
            ("1.5e3", 1500.0),
            ("2E-3", 0.002),
            (".5", 0.5),
            ("5.", 5.0),
            ("1e+2", 100.0),
        ] {
            assert_eq!(parsed(text).nodes, vec![Ast::Number(value)], "{text}");
        }
    }

    #[test]
    fn errors_name_the_column() {
        let cases = [
            ("x + ", 5, "expected a number"),
            ("x + $", 5, "unexpected character `$`"),
            ("sin x", 1, "is a function"),
            ("foo(x)", 1, "unknown function `foo`"),
            ("atan2(x)", 8, "atan2 takes 2 arguments"),
            ("sin(x, y)", 6, "sin takes 1 argument"),
            ("(x + y", 7, "expected `)`"),
            ("x y", 3, "unexpected `y`"),
            ("1e999", 1, "beyond the largest number"),
            ("θ + x", 1, "unexpected character `θ`"),
            ("x + θ", 5, "unexpected character `θ`"),
            ("", 1, "expected a number"),
        ];
        for (text, column, reason) in cases {
            let error = error(text);
            assert_eq!(error.column(), Some(column), "{text}: {error}");
            assert!(error.to_string().contains(reason), "{text}: {error}");
        }
    }

    #[test]
    fn nesting_and_size_are_bounded() {
        let deep = format!("{}x{}", "(".repeat(MAX_DEPTH + 1), ")".repeat(MAX_DEPTH + 1));
        assert!(error(&deep).to_string().contains("nested more than"));
        let signs = format!("{}x", "-".repeat(10 * MAX_DEPTH));
        assert!(error(&signs).to_string().contains("nested more than"));
        let long = vec!["x"; 600].join(" + ");
        let mut budget = 1000;
        assert!(
            parse("test", &long, &mut budget)
                .expect_err("over budget")
                .to_string()
                .contains("more expression nodes")
        );
        let ok = format!("{}x{}", "(".repeat(MAX_DEPTH - 1), ")".repeat(MAX_DEPTH - 1));
        assert_eq!(parsed(&ok).nodes.len(), 1);
    }
}
