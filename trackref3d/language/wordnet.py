"""A reader of the WordNet 3.0 noun database in its distribution format (``wndb(5WN)``), nouns only.

Files read from the database folder (Debian's ``wordnet-base`` installs them at ``/usr/share/wordnet``;
``TRACKREF3D_WORDNET`` or ``root=`` points elsewhere):

- ``index.noun``: ``lemma pos synset_cnt p_cnt [ptr_symbol...] sense_cnt tagsense_cnt offset...``, the
  offsets in WordNet's sense order (most frequent sense first);
- ``data.noun``: one synset per line at byte ``offset``:
  ``offset lex_filenum ss_type w_cnt(hex) word lex_id ... p_cnt ptr... | gloss``, a pointer being
  ``symbol offset pos source/target`` (``@`` hypernym, ``@i`` instance hypernym, ``~`` hyponym,
  ``~i`` instance hyponym);
- ``noun.exc``: irregular inflections, ``inflected base...`` (morphy's exception list);
- the lexicographer file names (``lexnames(5WN)``): ``lexnames`` in the folder (the layout nltk reads),
  else the ``lexnames.5WN`` manual page ``wordnet-base`` installs, whose table lists ``number name``.

:func:`wordnet` opens a database once per folder. A missing or malformed database is a
:class:`LexiconError` naming the file and the fix.
"""

from __future__ import annotations

import functools
import gzip
import os
import re
from dataclasses import dataclass
from pathlib import Path

from trackref3d.errors import TrackRef3DError
from trackref3d.language.phrasing import regular_plural

DEFAULT_ROOT = "/usr/share/wordnet"
ENV_ROOT = "TRACKREF3D_WORDNET"
LEXNAMES_MANPAGE = "/usr/share/man/man5/lexnames.5WN.gz"
INSTALL_HINT = (
    "install WordNet 3.0 (Debian: apt-get install wordnet-base wordnet-sense-index; `make test` and `make demo` "
    f"do it when root), set {ENV_ROOT} to its database folder, or pass --lexicon none"
)
#: morphy(7WN)'s detachment rules for nouns: (inflected suffix, base suffix), tried in this order.
NOUN_DETACHMENT = (
    ("s", ""),
    ("ses", "s"),
    ("xes", "x"),
    ("zes", "z"),
    ("ches", "ch"),
    ("shes", "sh"),
    ("men", "man"),
    ("ies", "y"),
)
_LEXNAME_ROW = re.compile(r"^(\d\d)\s+([a-z]+\.[A-Za-z]+)\b")


class LexiconError(TrackRef3DError):
    """The WordNet database is missing or malformed (names the file and the fix)."""


@dataclass(frozen=True)
class Synset:
    """One noun synset.

    Attributes:
        offset: its byte offset in ``data.noun`` (its id).
        lexname: its lexicographer file (``noun.artifact``, ``noun.food``, ...).
        lemmas: its words, spaces for WordNet's underscores, in the database's order.
        hypernyms: offsets of its hypernyms and instance hypernyms.
        hyponyms: offsets of its hyponyms and instance hyponyms.
        gloss: its definition (examples included).
    """

    offset: int
    lexname: str
    lemmas: tuple[str, ...]
    hypernyms: tuple[int, ...]
    hyponyms: tuple[int, ...]
    gloss: str

    @property
    def head(self) -> str:
        """The synset's first lemma (the word WordNet names it by)."""
        return self.lemmas[0]


def _words(text: str) -> str:
    return " ".join(text.replace("_", " ").split()).lower()


class WordNet:
    """The noun database in folder ``root`` (see the module docstring)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.index = self._read_index()
        self.exceptions = self._read_exceptions()
        self.lexnames = self._read_lexnames()
        data = self.root / "data.noun"
        try:
            self._data = data.read_bytes()
        except OSError as exc:
            raise LexiconError(str(data), f"cannot read the WordNet noun data ({exc.strerror}); {INSTALL_HINT}") from exc
        self._cache: dict[int, Synset] = {}
        self._depths: dict[int, int] = {}

    def _lines(self, name: str) -> list[str]:
        path = self.root / name
        try:
            return path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError as exc:
            raise LexiconError(str(path), f"cannot read the WordNet database ({exc.strerror}); {INSTALL_HINT}") from exc

    def _read_index(self) -> dict[str, tuple[int, ...]]:
        out = {}
        for i, line in enumerate(self._lines("index.noun")):
            if not line or line.startswith(" "):  # the licence header lines start with two spaces
                continue
            f = line.split()
            try:
                p_cnt = int(f[3])
                out[_words(f[0])] = tuple(int(x) for x in f[4 + p_cnt + 2 :])
            except (IndexError, ValueError) as exc:
                raise LexiconError(f"{self.root / 'index.noun'} line {i + 1}", f"malformed index entry ({exc})") from exc
        if not out:
            raise LexiconError(str(self.root / "index.noun"), f"no noun lemmas; {INSTALL_HINT}")
        return out

    def _read_exceptions(self) -> dict[str, tuple[str, ...]]:
        out: dict[str, tuple[str, ...]] = {}
        for line in self._lines("noun.exc"):
            f = line.split()
            if len(f) >= 2:
                out[_words(f[0])] = tuple(_words(b) for b in f[1:])
        return out

    def _read_lexnames(self) -> dict[int, str]:
        local = self.root / "lexnames"
        if local.is_file():
            rows = [ln.split() for ln in local.read_text(encoding="utf-8").splitlines() if ln.strip()]
            found = {int(r[0]): r[1] for r in rows if len(r) >= 2 and r[0].isdigit()}
            where = str(local)
        else:
            try:
                with gzip.open(LEXNAMES_MANPAGE, "rt", encoding="utf-8", errors="replace") as fh:
                    text = fh.read()
            except OSError as exc:
                raise LexiconError(
                    f"{local} or {LEXNAMES_MANPAGE}",
                    f"no list of lexicographer files (lexnames(5WN)); {INSTALL_HINT}",
                ) from exc
            found = {int(m.group(1)): m.group(2) for m in map(_LEXNAME_ROW.match, text.splitlines()) if m}
            where = LEXNAMES_MANPAGE
        if not any(n.startswith("noun.") for n in found.values()):
            raise LexiconError(where, "lists no noun lexicographer files")
        return found

    def synset(self, offset: int) -> Synset:
        """The synset at ``offset`` of ``data.noun`` (LexiconError when no synset starts there)."""
        got = self._cache.get(offset)
        if got is not None:
            return got
        end = self._data.find(b"\n", offset)
        line = self._data[offset : end if end >= 0 else None].decode("utf-8", errors="replace")
        where = f"{self.root / 'data.noun'} offset {offset}"
        body, _, gloss = line.partition(" | ")
        f = body.split()
        try:
            if int(f[0]) != offset:
                raise ValueError("the line there is not that synset")
            w_cnt = int(f[3], 16)
            lemmas = tuple(_words(re.sub(r"\(.*\)$", "", f[4 + 2 * i])) for i in range(w_cnt))
            at = 4 + 2 * w_cnt
            p_cnt = int(f[at])
            ptrs = [f[at + 1 + 4 * i : at + 5 + 4 * i] for i in range(p_cnt)]
        except (IndexError, ValueError) as exc:
            raise LexiconError(where, f"malformed synset ({exc})") from exc
        up = tuple(int(p[1]) for p in ptrs if p[0] in ("@", "@i") and p[2] == "n")
        down = tuple(int(p[1]) for p in ptrs if p[0] in ("~", "~i") and p[2] == "n")
        lexname = self.lexnames.get(int(f[1]), f"lexfile.{int(f[1])}")
        got = Synset(offset, lexname, lemmas, up, down, gloss.strip())
        self._cache[offset] = got
        return got

    def base_forms(self, word: str) -> list[str]:
        """The noun lemmas ``word`` may be an inflection of, morphy-style: the word itself when WordNet
        lists it, its exceptions (``mice`` -> ``mouse``), then the detachment rules; a multi-word term
        inflects its last word (``coffee mugs`` -> ``coffee mug``)."""
        w = _words(word)
        if not w:
            return []
        out = [w] if w in self.index else []
        out += [b for b in self.exceptions.get(w, ()) if b in self.index]
        stem, _, last = w.rpartition(" ")
        prefix = f"{stem} " if stem else ""
        for b in self.exceptions.get(last, ()) if stem else ():
            if prefix + b in self.index:
                out.append(prefix + b)
        for suffix, base in NOUN_DETACHMENT:
            if last.endswith(suffix) and len(last) > len(suffix):
                cand = prefix + last[: len(last) - len(suffix)] + base
                if cand in self.index:
                    out.append(cand)
        return list(dict.fromkeys(out))

    def synsets(self, word: str) -> list[Synset]:
        """Every noun synset of ``word`` or its base forms, in WordNet's sense order."""
        offsets = [o for b in self.base_forms(word) for o in self.index[b]]
        return [self.synset(o) for o in dict.fromkeys(offsets)]

    def plurals(self, lemma: str) -> list[str]:
        """Plural forms of the noun ``lemma``: the inflections ``noun.exc`` maps to it, else the regular
        English rule on its last word (``-s``; ``-es`` after s, x, z, ch, sh; consonant + ``y`` -> ``-ies``),
        kept only when morphy maps it back to ``lemma``."""
        w = _words(lemma)
        irregular = [inf for inf, bases in self.exceptions.items() if w in bases and inf != w]
        if irregular:
            return sorted(irregular)
        stem, _, last = w.rpartition(" ")
        form = f"{stem} {regular_plural(last)}" if stem else regular_plural(last)
        return [form] if w in self.base_forms(form) else []

    def depth(self, offset: int) -> int:
        """The synset's shortest hypernym path length to a root (``entity`` is 0)."""
        got = self._depths.get(offset)
        if got is None:
            ups = self.synset(offset).hypernyms
            got = 0 if not ups else 1 + min(self.depth(u) for u in ups)
            self._depths[offset] = got
        return got


@functools.lru_cache(maxsize=4)
def _open(root: str) -> WordNet:
    return WordNet(root)


def wordnet(root: str | os.PathLike | None = None) -> WordNet:
    """The WordNet noun database at ``root`` (default ``$TRACKREF3D_WORDNET``, else ``/usr/share/wordnet``),
    opened once per folder. LexiconError (naming the folder and the fix) when it is not there."""
    path = Path(root or os.environ.get(ENV_ROOT) or DEFAULT_ROOT)
    if not (path / "data.noun").is_file() or not (path / "index.noun").is_file():
        raise LexiconError(str(path), f"no WordNet 3.0 noun database (data.noun, index.noun) here; {INSTALL_HINT}")
    return _open(str(path.resolve()))
