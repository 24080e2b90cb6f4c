"""What the loaded model is: config name, query kind, input size, tracker thresholds, manifest."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends

from service.deps import get_engine, require_api_key
from service.schemas import ModelInfo

router = APIRouter(tags=["model"], dependencies=[Depends(require_api_key)])


@router.get("/v1/model", response_model=ModelInfo, summary="summary of the served model's manifest")
def model_info(engine: Annotated[Any, Depends(get_engine)]) -> ModelInfo:
    cfg = engine.config
    manifest = {k: v for k, v in dict(engine.manifest).items() if k != "config"}
    return ModelInfo(
        config_name=cfg.name,
        query_kind=engine.query_kind,
        max_text_tokens=engine.tokenizer["max_tokens"] if engine.tokenizer else None,
        image_hw=[cfg.input.image_height, cfg.input.image_width],
        sample_rate_hz=cfg.input.sample_rate_hz,
        tracker=dict(vars(cfg.tracker)),
        manifest=manifest,
    )
