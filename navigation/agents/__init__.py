"""Learned navigation agents trained on a release: the R2R seq2seq baseline and the paper's agent (section 4).

Both read a release only through the public model side (:mod:`navigation.release`,
:mod:`navigation.dataset`, :mod:`navigation.env`, :mod:`navigation.graph`,
:mod:`navigation.evaluate`), as any user's model would, and write the R2R
predictions that ``python -m navigation evaluate`` scores.

- :mod:`navigation.agents.config`: one dataclass of settings per agent
  (:class:`~navigation.agents.config.Seq2SeqConfig`,
  :class:`~navigation.agents.config.Talk2NavConfig`); torch-free.
- :mod:`navigation.agents.episodes`: the torch-free side: the vocabulary, the
  per-node visual inputs (a north-aligned panorama thumbnail cached once per
  release, and its fixed sector encoding), the road sectors, and batched
  student-forcing rollouts with their teacher actions.
- :mod:`navigation.agents.seq2seq`: Anderson et al.'s seq2seq ("student
  forcing" in the paper's tables 3 and 5).
- :mod:`navigation.agents.talk2nav`: the paper's agent, component by component.
- :mod:`navigation.agents.train`: training, checkpoints, the curve, predictions
  (``python -m navigation train`` and ``predict``).

No pretrained weights are downloaded: every module is trained from scratch on
the release. The modules that need torch import it themselves; importing this
package imports none of them.
"""

#: The agents ``python -m navigation train --agent`` knows.
AGENTS = ("seq2seq", "talk2nav")
