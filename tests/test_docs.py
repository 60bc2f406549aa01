"""The Markdown files: every relative link resolves (the file exists, and so does the heading an anchor names),
the hyperparameter page says what the code applies, and the analysis cites the paper's values."""

import glob
import os
import re

import suites  # study/, on the path by conftest.py

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def markdown_files():
    files = (
        glob.glob(os.path.join(ROOT, "*.md"))
        + glob.glob(os.path.join(ROOT, "docs", "*.md"))
        + glob.glob(os.path.join(ROOT, "results", "*.md"))
    )
    return sorted(files)


def anchors(path):
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    with open(path) as f:
        headings = [line.lstrip("#").strip() for line in f if line.startswith("#")]
    return {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in headings}


def test_every_relative_link_resolves():
    broken = []
    for path in markdown_files():
        with open(path) as f:
            text = re.sub(r"```.*?```", "", f.read(), flags=re.S)
        for target in LINK.findall(text):
            if re.match(r"[a-z]+:", target):
                continue  # http:, https:, mailto:
            file, _, anchor = target.partition("#")
            resolved = os.path.normpath(os.path.join(os.path.dirname(path), file)) if file else path
            if not os.path.exists(resolved):
                broken.append(f"{os.path.relpath(path, ROOT)}: {target} (no such file)")
            elif anchor and resolved.endswith(".md") and anchor not in anchors(resolved):
                broken.append(f"{os.path.relpath(path, ROOT)}: {target} (no such heading)")
    assert markdown_files() and not broken, "\n".join(broken)


def test_the_hyperparameter_page_is_table_2_as_the_code_applies_it():
    """docs/hyperparameters.md lists every (task, dataset) of b3c_coda.PAPER_ALPHA_M with its alpha and M, and
    the shared defaults it names are the scripts' defaults."""
    import b3c_coda
    import omiga_coda

    with open(os.path.join(ROOT, "docs", "hyperparameters.md")) as f:
        text = f.read()
    rows = re.findall(r"^\| `([\w.*-]+)` \| `([\w-]+)` \| ([\d.]+) \| ([\d.]+) \|$", text, flags=re.M)
    listed = {("pp" if task == "pp-*" else task, dataset): (float(alpha), float(m)) for task, dataset, alpha, m in rows}
    expected = {
        (family, dataset): (float(a), float(m))
        for family, datasets in b3c_coda.PAPER_ALPHA_M.items()
        for dataset, (a, m) in datasets.items()
    }
    assert listed == expected
    defaults = dict(re.findall(r"^\| `--([\w-]+)` \| ([\d.e-]+)", text, flags=re.M))
    for module in (b3c_coda, omiga_coda):
        for name in ("batch-size", "learning-rate", "gamma", "tau", "grad-clip", "hidden", "message-dim", "heads"):
            assert float(defaults[name]) == float(getattr(module.Args(), name.replace("-", "_"))), name
    for module, names in ((b3c_coda, ("beta", "mixer-embed")), (omiga_coda, ("alpha", "action-eps", "mixer-hidden"))):
        for name in names:
            assert float(defaults[name]) == float(getattr(module.Args(), name.replace("-", "_"))), name


def test_every_suite_is_named_in_the_sweeps_help_and_in_the_study_page():
    """`--suite`'s help and docs/study.md's commands list the suites by hand: a new suite must join both."""
    with open(os.path.join(ROOT, "study", "sweep.py")) as f:
        help_text = re.search(r'suite: str \| None = None\n    """(.*?)"""', f.read(), re.S).group(1)
    with open(os.path.join(ROOT, "docs", "study.md")) as f:
        page = f.read()
    named = set(re.findall(r"[\w.-]+", help_text))
    assert [s for s in suites.SUITES if s not in named] == []
    assert [s for s in suites.SUITES if f"--suite {s} " not in page] == []
