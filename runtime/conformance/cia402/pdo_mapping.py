"""Step 2a: the PDOs remapped by the CiA 301 sequence and read back (D4.1, D4.2), the unused ones
disabled."""

from __future__ import annotations

from collections.abc import Sequence

import canopen
from canopen.sdo import SdoAbortedError

from runtime.conformance.cia402.harness import NodeSuiteBase
from runtime.conformance.cia402.objects import (
    ABORT_NO_OBJECT,
    PDO_NOT_VALID,
    RPDO1_OBJECTS,
    TPDO1_OBJECTS,
    TPDO2_OBJECTS,
)


class PdoMappingSteps(NodeSuiteBase):
    """The PDO mapping of ``Cia402Conformance``."""

    # 2 ---------------------------------------------------------------- PDO mapping

    def _pdo_mapping(self) -> None:
        ok: dict[str, bool] = {}
        for clause, maps, name in (
            ("D4.1", ((self.node.rpdo, 1, 0x200, RPDO1_OBJECTS),), "RPDO1 mapping"),
            (
                "D4.2",
                ((self.node.tpdo, 1, 0x180, TPDO1_OBJECTS), (self.node.tpdo, 2, 0x280, TPDO2_OBJECTS)),
                "TPDO1/TPDO2 mapping",
            ),
        ):
            ok[clause] = False
            with self.step(name, (clause,)):
                texts, problems = [], []
                for pdos, number, base, objects in maps:
                    text, problem = self._remap(pdos, number, base + self.node_id, objects)
                    texts.append(text)
                    problems += [problem] if problem else []
                ok[clause] = not problems
                self.check(name, (clause,), not problems, "; ".join(texts), "; ".join(problems))
        with self.step("unused PDOs disabled", ("D4.1", "D4.2")):
            for pdos, numbers, base in ((self.node.rpdo, (2, 3, 4), 0x200), (self.node.tpdo, (3, 4), 0x180)):
                for number in numbers:
                    self._disable_pdo(pdos[number], base + (number - 1) * 0x100 + self.node_id)
        self.ctx.pdo_ok = all(ok.values())

    def _remap(
        self, pdos: canopen.pdo.PdoBase, number: int, cob_id: int, objects: Sequence[tuple[int, int, int]]
    ) -> tuple[str, str]:
        """Map ``objects`` into PDO ``number``, type 1, by canopen's remap sequence; read it back.

        Returns (what the drive holds, what is wrong with it or "").
        """
        pdo = pdos[number]
        pdo.clear()
        for index, sub, _ in objects:
            pdo.add_variable(index, sub)
        pdo.cob_id = cob_id
        pdo.trans_type = 1
        pdo.enabled = True
        pdo.rtr_allowed = pdos is self.node.rpdo  # TPDOs: bit 30 set, no RTR (the host never asks)
        pdo.save()
        pdo.read()  # what the drive now holds
        got = tuple((v.index, v.subindex, v.length) for v in pdo.map)
        kind = "RPDO" if pdos is self.node.rpdo else "TPDO"
        text = (
            f"{kind}{number} 0x{pdo.cob_id:03X} {'valid' if pdo.enabled else 'NOT VALID'},"
            f" type {pdo.trans_type}: " + " + ".join(f"0x{i:04X}:{s:02X}/{n}" for i, s, n in got)
        )
        problems = []
        if got != tuple(objects):
            problems.append(f"{kind}{number} maps {got}, not {tuple(objects)}")
        if pdo.trans_type != 1 or not pdo.enabled or pdo.cob_id != cob_id:
            problems.append(
                f"{kind}{number} reads COB-ID 0x{pdo.cob_id:X} {'valid' if pdo.enabled else 'not valid'},"
                f" type {pdo.trans_type}"
            )
        return text, "; ".join(problems)

    def _disable_pdo(self, pdo: canopen.pdo.PdoMap, cob_id: int) -> None:
        """Mark a PDO the suite does not use invalid (COB-ID bit 31): only the tested ones on the bus."""
        try:
            pdo.com_record[1].raw = cob_id | PDO_NOT_VALID
        except SdoAbortedError as err:
            if err.code != ABORT_NO_OBJECT:  # a drive with fewer PDO channels
                raise
