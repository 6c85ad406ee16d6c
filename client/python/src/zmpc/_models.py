"""A plant model for a session config from SymPy expressions or from a CasADi Function.

Both return the ``model`` object of a ``{"plant": {"model": ...}}`` config
(docs/protocol.md, "Model plants"): the states' and inputs' names, ``parameters``,
``definitions`` (shared subexpressions) and ``ode``, each expression written in the
server's expression language. Nothing is evaluated here: the server parses, checks
and differentiates the text.

SymPy and CasADi are optional (``pip install zmpc[models]``); each function imports its
library when called.
"""

import math
import re
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def _number(value: float) -> str:
    """A finite number as the language reads it back to the same float."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"a model holds only finite numbers, got {value}")
    text = repr(value)
    return f"({text})" if value < 0 else text


def _checked_names(names: Iterable[str], what: str) -> List[str]:
    names = [str(name) for name in names]
    for name in names:
        if not _IDENTIFIER.match(name):
            raise ValueError(f"{what}: {name!r} is not a name of the model language (letters, digits, _)")
    return names


def _fresh_prefix(taken: Iterable[str], stem: str) -> str:
    """A prefix that starts none of the names `taken`."""
    taken = list(taken)
    prefix = stem
    while any(name.startswith(prefix) for name in taken):
        prefix = "_" + prefix
    return prefix


def model_from_sympy(
    states: Sequence[Any],
    inputs: Sequence[Any],
    ode: Union[Sequence[Any], Mapping[Any, Any]],
    parameters: Optional[Mapping[Any, float]] = None,
) -> Dict[str, Any]:
    """The model of dx/dt = ``ode`` in the SymPy symbols ``states`` and ``inputs``.

    ``ode`` is one expression per state, in state order, or a mapping from each state to
    its expression. ``parameters`` maps further symbols to their values; they stay names
    in the model, so that a tune can change them. Common subexpressions become
    ``definitions`` (SymPy's ``cse``).
    """
    import sympy

    state_symbols = [sympy.Symbol(s) if isinstance(s, str) else s for s in states]
    input_symbols = [sympy.Symbol(s) if isinstance(s, str) else s for s in inputs]
    parameters = {sympy.Symbol(k) if isinstance(k, str) else k: float(v) for k, v in (parameters or {}).items()}
    if isinstance(ode, Mapping):
        by_state = {sympy.Symbol(k) if isinstance(k, str) else k: v for k, v in ode.items()}
        missing = [s for s in state_symbols if s not in by_state]
        if missing or len(by_state) != len(state_symbols):
            raise ValueError(f"ode must give one expression per state; missing {missing}")
        expressions = [sympy.sympify(by_state[s]) for s in state_symbols]
    else:
        expressions = [sympy.sympify(e) for e in ode]
        if len(expressions) != len(state_symbols):
            raise ValueError(f"ode has {len(expressions)} expressions for {len(state_symbols)} states")
    names = _checked_names([s.name for s in state_symbols + input_symbols + list(parameters)], "a name")
    known = set(state_symbols) | set(input_symbols) | set(parameters)
    for expression in expressions:
        unknown = expression.free_symbols - known
        if unknown:
            raise ValueError(f"ode uses {sorted(map(str, unknown))}, which are neither states, inputs nor parameters")
    prefix = _fresh_prefix(names, "cse")
    replacements, reduced = sympy.cse(expressions, symbols=sympy.numbered_symbols(prefix))
    printer = _SympyPrinter()
    return {
        "states": [s.name for s in state_symbols],
        "inputs": [s.name for s in input_symbols],
        "parameters": {p.name: value for p, value in parameters.items()},
        "definitions": {symbol.name: printer.doprint(value) for symbol, value in replacements},
        "ode": {s.name: printer.doprint(e) for s, e in zip(state_symbols, reduced)},
    }


def _sympy_printer_class():
    from sympy.printing.str import StrPrinter

    class Printer(StrPrinter):
        """SymPy's own text, with the language's spellings of what differs."""

        def _print_Float(self, expr):
            return _number(float(expr))

        def _print_Integer(self, expr):
            return _number(float(expr)) if abs(int(expr)) >= 2**53 else ("(%d)" % expr if expr < 0 else "%d" % expr)

        def _print_Rational(self, expr):
            return f"({self._print(expr.p)}/{self._print(expr.q)})"

        def _print_Pi(self, expr):
            return _number(math.pi)

        def _print_Exp1(self, expr):
            return _number(math.e)

        def _print_Abs(self, expr):
            return f"abs({self._print(expr.args[0])})"

        def _print_Min(self, expr):
            return self._fold("min", expr.args)

        def _print_Max(self, expr):
            return self._fold("max", expr.args)

        def _fold(self, name, args):
            text = self._print(args[0])
            for arg in args[1:]:
                text = f"{name}({text}, {self._print(arg)})"
            return text

        def _print_Pow(self, expr, rational=False):
            base, exponent = expr.args
            if exponent == sympy_half():
                return f"sqrt({self._print(base)})"
            return f"({self._print(base)})^({self._print(exponent)})"

        def emptyPrinter(self, expr):
            raise ValueError(f"{expr!r} has no spelling in the model language")

    return Printer


def sympy_half():
    import sympy

    return sympy.Rational(1, 2)


class _SympyPrinter:
    """Prints a SymPy expression in the model language (a class made on first use, so
    that importing zmpc never imports SymPy)."""

    def __init__(self):
        self._printer = _sympy_printer_class()()

    def doprint(self, expression) -> str:
        return self._printer.doprint(expression)


def model_from_casadi(
    f: Any,
    states: Optional[Sequence[str]] = None,
    inputs: Optional[Sequence[str]] = None,
) -> Dict[str, Any]:
    """The model of a CasADi ``Function`` f(x, u) -> dx/dt on SX (an MX Function is
    expanded first).

    Its graph is walked instruction by instruction (``n_instructions``,
    ``instruction_id``, ``instruction_input``, ``instruction_output``,
    ``instruction_constant``), each operation becoming a definition, so that every
    shared subexpression of the Function stays one. ``states`` and ``inputs`` name x's
    and u's entries (default ``x0 …`` and ``u0 …``). Its constants are numbers in the
    model; a value that a tune should change must be a state or input of ``f`` to stay
    a name, which this form does not have (use :func:`model_from_sympy`).
    """
    import casadi as ca

    if f.n_in() != 2 or f.n_out() != 1:
        raise ValueError(f"f must map (x, u) to dx/dt, got {f.n_in()} inputs and {f.n_out()} outputs")
    if not f.is_a("SXFunction"):
        f = f.expand()
    nx, nu = f.nnz_in(0), f.nnz_in(1)
    if f.nnz_out(0) != nx or f.size1_in(0) * f.size2_in(0) != nx or f.size1_in(1) * f.size2_in(1) != nu:
        raise ValueError("f's x, u and dx/dt must be dense vectors, dx/dt as long as x")
    state_names = _checked_names(states if states is not None else [f"x{i}" for i in range(nx)], "states")
    input_names = _checked_names(inputs if inputs is not None else [f"u{i}" for i in range(nu)], "inputs")
    if (len(state_names), len(input_names)) != (nx, nu):
        raise ValueError(f"f has {nx} states and {nu} inputs; {len(state_names)} and {len(input_names)} names given")
    prefix = _fresh_prefix(state_names + input_names, "w")
    unary = {
        ca.OP_NEG: "-({})",
        ca.OP_SQRT: "sqrt({})",
        ca.OP_SQ: "({})^2",
        ca.OP_TWICE: "2*({})",
        ca.OP_INV: "1/({})",
        ca.OP_SIN: "sin({})",
        ca.OP_COS: "cos({})",
        ca.OP_TAN: "tan({})",
        ca.OP_ASIN: "asin({})",
        ca.OP_ACOS: "acos({})",
        ca.OP_ATAN: "atan({})",
        ca.OP_SINH: "sinh({})",
        ca.OP_COSH: "cosh({})",
        ca.OP_TANH: "tanh({})",
        ca.OP_EXP: "exp({})",
        ca.OP_LOG: "log({})",
        ca.OP_FABS: "abs({})",
        ca.OP_ASSIGN: "{}",
    }
    binary = {
        ca.OP_ADD: "{} + {}",
        ca.OP_SUB: "{} - ({})",
        ca.OP_MUL: "({})*({})",
        ca.OP_DIV: "({})/({})",
        ca.OP_POW: "({})^({})",
        ca.OP_CONSTPOW: "({})^({})",
        ca.OP_FMIN: "min({}, {})",
        ca.OP_FMAX: "max({}, {})",
        ca.OP_ATAN2: "atan2({}, {})",
    }
    slots: Dict[int, str] = {}
    definitions: Dict[str, str] = {}
    ode: Dict[str, str] = {}
    for k in range(f.n_instructions()):
        op, outputs, operands = f.instruction_id(k), f.instruction_output(k), f.instruction_input(k)
        if op == ca.OP_INPUT:
            names = state_names if operands[0] == 0 else input_names
            slots[outputs[0]] = names[operands[1]]
        elif op == ca.OP_CONST:
            slots[outputs[0]] = _number(f.instruction_constant(k))
        elif op == ca.OP_OUTPUT:
            ode[state_names[outputs[1]]] = slots[operands[0]]
        elif op in unary or op in binary:
            template = unary.get(op) or binary[op]
            text = template.format(*(slots[i] for i in operands[: 1 if op in unary else 2]))
            name = f"{prefix}{k}"
            definitions[name] = text
            slots[outputs[0]] = name
        else:
            raise ValueError(f"CasADi operation {op} at instruction {k} has no spelling in the model language")
    for name in state_names:
        ode.setdefault(name, "0")
    return {
        "states": state_names,
        "inputs": input_names,
        "parameters": {},
        "definitions": definitions,
        "ode": {name: ode[name] for name in state_names},
    }
