"""How the test kit reports a broken contract.

Every check collects all the problems it finds before failing, so an author fixes them in one pass; the exception is an
`AssertionError` subclass, so pytest shows it like any failed assert, one problem per line.
"""

from __future__ import annotations


class ContractViolation(AssertionError):
    """A plugin breaks a modfl contract. `problems` holds one line per finding: what is wrong, then how to fix it."""

    def __init__(self, check: str, problems: list[str]):
        self.check = check
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{check}: {len(self.problems)} problem(s)\n{lines}")


class Findings:
    """Collects problems for one check and raises them together."""

    def __init__(self, check: str):
        self.check = check
        self.problems: list[str] = []

    def add(self, problem: str) -> None:
        if problem not in self.problems:
            self.problems.append(problem)

    def __bool__(self) -> bool:
        return bool(self.problems)

    def raise_if_any(self) -> None:
        if self.problems:
            raise ContractViolation(self.check, self.problems)


def short(items, n: int = 4) -> str:
    items = list(items)
    s = ", ".join(str(i) for i in items[:n])
    return s + (f", ... (+{len(items) - n} more)" if len(items) > n else "")
